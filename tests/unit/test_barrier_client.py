"""The spaces' barrier client against a master that does what the real one never does: pings in
the middle of a step, fragments a release, or goes away. Real sockets on 127.0.0.1; the master
side is the ``websockets`` library's own server protocol, driven by hand in a thread."""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable

import pytest
from websockets.frames import Frame, Opcode
from websockets.server import ServerProtocol

from runespace.barrier_client import BarrierClient, SpaceIdentity
from runespace.protocol import Release

Script = Callable[[socket.socket, ServerProtocol], None]


def _master(script: Script) -> tuple[str, threading.Thread, list]:
    """A one-connection master: the handshake, then ``script``; what the client sent back."""
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    received: list = []

    def serve() -> None:
        conn, _ = listener.accept()
        listener.close()
        ws = ServerProtocol()
        while not (events := ws.events_received()):
            ws.receive_data(conn.recv(1 << 16))
        ws.send_response(ws.accept(events[0]))
        conn.sendall(b"".join(ws.data_to_send()))
        while not (frames := ws.events_received()):  # the arrival at barrier 0
            ws.receive_data(conn.recv(1 << 16))
        received.extend(frames)
        script(conn, ws)
        conn.settimeout(2.0)
        try:
            while data := conn.recv(1 << 16):
                ws.receive_data(data)
                received.extend(ws.events_received())
        except OSError:
            pass
        conn.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return f"http://127.0.0.1:{port}", thread, received


RELEASE = Release(step=0, t=0.0, step_s=0.25).to_json()


def test_a_ping_in_the_middle_of_a_step_is_answered_and_the_release_still_arrives():
    def ping_then_release(conn: socket.socket, ws: ServerProtocol) -> None:
        ws.send_ping(b"are you there")
        conn.sendall(b"".join(ws.data_to_send()) + Frame(Opcode.TEXT, RELEASE).serialize(
            mask=False))

    url, thread, received = _master(ping_then_release)
    with BarrierClient(SpaceIdentity(url, "rb01", "tok")) as client:
        assert client.arrive(0).step == 0
    thread.join(5)
    assert [f.opcode for f in received[:2]] == [Opcode.TEXT, Opcode.PONG]
    assert received[1].data == b"are you there"


def test_a_release_in_fragments_is_put_back_together():
    def fragments(conn: socket.socket, ws: ServerProtocol) -> None:
        half = len(RELEASE) // 2
        conn.sendall(Frame(Opcode.TEXT, RELEASE[:half], fin=False).serialize(mask=False)
                     + Frame(Opcode.CONT, RELEASE[half:]).serialize(mask=False))

    url, thread, _ = _master(fragments)
    with BarrierClient(SpaceIdentity(url, "rb01", "tok")) as client:
        assert client.arrive(0) == Release(step=0, t=0.0, step_s=0.25)
    thread.join(5)


def test_a_master_that_goes_away_ends_the_wait_with_a_connection_error():
    def vanish(conn: socket.socket, ws: ServerProtocol) -> None:
        conn.shutdown(socket.SHUT_RDWR)

    url, thread, _ = _master(vanish)
    client = BarrierClient(SpaceIdentity(url, "rb01", "tok"))
    with pytest.raises(ConnectionError, match="closed the barrier channel"):
        client.arrive(0)
    client.close()
    thread.join(5)
