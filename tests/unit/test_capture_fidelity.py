"""Matching the two taps: a packet is the same IP packet on both, whatever a router or the
checksum offload changed, and a datagram longer than the MTU, sent whole and delivered as
fragments (or, on the medium, tapped as fragments on both sides), counts once, delivered
when all its fragments are, against the model's loss for all of them getting through."""

from __future__ import annotations

import struct

import pytest

from channel.capture.fidelity import pair_counts
from channel.capture.pcapng import LINKTYPE_ETHERNET, LINKTYPE_RAW, Packet

A, B = "10.9.0.2", "10.9.0.3"
ETHER = b"\x02" * 6 + b"\x02\x00\x00\x00\x00\x02" + b"\x08\x00"
MTU_PAYLOAD = 1480  # a 1,500-byte MTU less the IP header


def ipv4(ident: int, payload: bytes, offset: int = 0, more: bool = False, ttl: int = 64,
         total: int | None = None) -> bytes:
    flags = (0x2000 if more else 0) | (offset // 8)
    return struct.pack("!BBHHHBBH4s4s", 0x45, 0, total or 20 + len(payload), ident, flags,
                       ttl, 17, 0xBEEF, bytes(map(int, A.split("."))),
                       bytes(map(int, B.split(".")))) + payload


def udp(length: int, seq: int) -> bytes:
    body = seq.to_bytes(4, "big") * (length // 4)
    return struct.pack("!HHHH", 5000, 7200, 8 + len(body), 0x1234) + body


def fragments(ident: int, datagram: bytes, ttl: int = 64) -> list[bytes]:
    out = []
    for start in range(0, len(datagram), MTU_PAYLOAD):
        piece = datagram[start : start + MTU_PAYLOAD]
        out.append(ipv4(ident, piece, start, start + MTU_PAYLOAD < len(datagram), ttl))
    return out


def sent(ip: bytes, step: int, raw: bool = True) -> Packet:
    data = ip if raw else ETHER + ip
    return Packet("a:sent", 1_000_000 * step, data[:128], len(data), f"step={step} t=0",
                  LINKTYPE_RAW if raw else LINKTYPE_ETHERNET)


def delivered(ip: bytes, step: int, late_ms: float = 20.0) -> Packet:
    frame = ETHER + ip
    return Packet("b:delivered", int(1_000_000 * (step + late_ms)), frame[:128], len(frame),
                  f"step={step} t=0")


@pytest.mark.parametrize("medium", [False, True])
def test_fragmented_datagrams_count_once_and_only_when_whole(medium: bool) -> None:
    packets = []
    for ident in range(1, 5):  # four datagrams of three fragments each; the 4th loses one
        datagram = udp(3000, ident)
        pieces = fragments(ident, datagram, ttl=64)
        if medium:  # tapped on the bridge: fragments on both sides
            packets += [sent(f, ident, raw=False) for f in pieces]
        else:  # ahead of IP fragmentation: whole
            packets.append(sent(ipv4(ident, datagram), ident))
        got = pieces if ident != 4 else pieces[:1] + pieces[2:]
        packets += [delivered(f, ident) for f in got]
    small = ipv4(9, udp(40, 9))  # one datagram under the MTU, its TTL and checksum changed
    routed = small[:8] + b"\x3f" + small[9:10] + b"\0\0" + small[12:]
    packets += [sent(small, 9), delivered(routed, 9)]
    pair = pair_counts(packets, {"a": A, "b": B}, [("a", "b")])[("a", "b")]
    assert (pair.sent, pair.delivered) == (5, 4)
    summary = pair.summary({k: (0.1, 20.0) for k in range(10)})
    assert summary["fragmented"] == 4
    # four datagrams of three fragments and one of one, at 10 % loss a packet
    want = (4 * (1 - 0.9**3) + 0.1) / 5
    assert summary["model"]["loss"] == pytest.approx(want, abs=1e-4)
    assert summary["delay_ms"]["median"] == pytest.approx(20.0)


def test_a_partial_checksum_on_the_sent_tap_still_matches() -> None:
    ip = ipv4(7, udp(100, 7))
    offloaded = ip[:26] + b"\x99\x99" + ip[28:]  # the UDP checksum as offload leaves it
    pair = pair_counts([sent(offloaded, 1), delivered(ip, 1)], {"a": A, "b": B},
                       [("a", "b")])[("a", "b")]
    assert (pair.sent, pair.delivered) == (1, 1)
