"""The barrier's frame fast path against the ``websockets`` library itself: what it serializes,
the splitter takes back whole however the stream is cut; what the splitter does not take is
passed on byte for byte, and the library's protocol then does what RFC 6455 says."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st
from websockets.client import ClientProtocol
from websockets.frames import CloseCode, Frame, Opcode
from websockets.protocol import State
from websockets.server import ServerProtocol
from websockets.uri import parse_uri

from runespace.wsframes import FrameSplitter, text_frame


def _bytes_of(size: int) -> bytes:
    return bytes(range(256)) * (size // 256) + bytes(size % 256)


# small ones and ones round the 16-bit length boundary (drawn as sizes: big binaries are slow)
payloads = st.one_of(st.binary(max_size=300), st.integers(65530, 65540).map(_bytes_of))


def _feed_in_pieces(splitter: FrameSplitter, stream: bytes, cuts: list[int]):
    out, at = [], 0
    for cut in [*sorted(c % (len(stream) + 1) for c in cuts), len(stream)]:
        out += splitter.feed(stream[at:cut])
        at = max(at, cut)
    return out


@given(st.lists(payloads, min_size=1, max_size=6), st.booleans(),
       st.lists(st.integers(min_value=0), max_size=12))
def test_every_data_frame_comes_back_whole_however_the_stream_is_cut(messages, masked, cuts):
    stream = b"".join(Frame(Opcode.BINARY, m).serialize(mask=masked) for m in messages)
    got = _feed_in_pieces(FrameSplitter(masked=masked, max_size=1 << 20), stream, cuts)
    assert got == [(True, m) for m in messages]


@given(st.binary(max_size=140), st.booleans(), st.booleans(), st.booleans(),
       st.sampled_from([Opcode.TEXT, Opcode.BINARY, Opcode.CONT, Opcode.PING]))
def test_a_frame_read_whole_and_alone_is_cut_as_it_is_in_pieces(payload, masked, mask_it, fin,
                                                                opcode):
    if opcode is Opcode.PING:  # a control frame is final and short
        payload, fin = payload[:125], True
    frame = Frame(opcode, payload, fin=fin).serialize(mask=mask_it)
    alone = FrameSplitter(masked=masked, max_size=1 << 20).feed(frame)  # the one-read path
    assert alone == _feed_in_pieces(FrameSplitter(masked=masked, max_size=1 << 20), frame, [1])
    taken = fin and opcode in (Opcode.TEXT, Opcode.BINARY) and mask_it == masked
    assert alone == ([(True, payload)] if taken else [(False, frame)])


def test_control_frames_fragments_and_wrong_masking_go_to_the_protocol_unchanged():
    ping = Frame(Opcode.PING, b"hi").serialize(mask=True)
    first = Frame(Opcode.TEXT, b"frag", fin=False).serialize(mask=True)
    rest = Frame(Opcode.CONT, b"ment").serialize(mask=True)
    unmasked = Frame(Opcode.TEXT, b"from a client, unmasked").serialize(mask=False)
    data = Frame(Opcode.TEXT, b'{"step":1}').serialize(mask=True)
    got = FrameSplitter(masked=True, max_size=1000).feed(ping + first + rest + data + unmasked)
    assert got == [(False, ping), (False, first), (False, rest), (True, b'{"step":1}'),
                   (False, unmasked)]


def _open_pair(server: ServerProtocol | None = None) -> tuple[ClientProtocol, ServerProtocol]:
    client = ClientProtocol(parse_uri("ws://master:7000/v1/spaces/barrier"))
    server = server or ServerProtocol()
    client.send_request(client.connect())
    for data in client.data_to_send():
        server.receive_data(data)
    server.send_response(server.accept(server.events_received()[0]))
    for data in server.data_to_send():
        client.receive_data(data)
    client.events_received()
    assert client.state is State.OPEN and server.state is State.OPEN
    return client, server


@pytest.mark.parametrize("size", [0, 1, 125, 126, 65535, 65536])
def test_text_frame_is_what_the_library_reads_on_either_side(size):
    client, server = _open_pair()
    payload = _bytes_of(size)
    server.receive_data(text_frame(payload, mask=True))
    client.receive_data(text_frame(payload, mask=False))
    ((to_server,), (to_client,)) = server.events_received(), client.events_received()
    assert (to_server.opcode, to_server.data) == (Opcode.TEXT, payload)
    assert (to_client.opcode, to_client.data) == (Opcode.TEXT, payload)


def test_a_frame_too_large_hands_the_rest_to_the_protocol_which_closes_with_1009():
    splitter = FrameSplitter(masked=True, max_size=100)
    big = Frame(Opcode.TEXT, bytes(500)).serialize(mask=True)
    assert splitter.feed(big[:20]) == [(False, big[:20])]
    assert splitter.feed(big[20:]) == [(False, big[20:])], "and everything after it"
    _, server = _open_pair(ServerProtocol(max_size=100))
    server.receive_data(big[:20])
    assert server.close_sent is not None and server.close_sent.code == CloseCode.MESSAGE_TOO_BIG
