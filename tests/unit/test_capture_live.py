"""A capture's live readers: each gets a valid pcapng of its own robots from the first byte,
packets as they are written, and one that falls behind is let go without the capture noticing."""

from __future__ import annotations

import socket
import time
from pathlib import Path

from channel.capture import capture as capture_module
from channel.capture import pcapng
from channel.capture.capture import Capture


class SocketTap:
    """A tap fed by the test: each datagram written to ``tx`` is one packet."""

    def __init__(self) -> None:
        self.tx, self.rx = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.rx.setblocking(False)

    def fileno(self) -> int:
        return self.rx.fileno()

    def read(self) -> list[tuple[int, bytes, int]]:
        out = []
        while True:
            try:
                data = self.rx.recv(65536)
            except BlockingIOError:
                return out
            out.append((time.time_ns(), data, len(data)))

    def close(self) -> None:
        self.tx.close()
        self.rx.close()


def wait_until(check, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_readers_get_their_own_robots_and_a_slow_one_is_let_go(tmp_path: Path,
                                                                monkeypatch) -> None:
    monkeypatch.setattr(capture_module, "LIVE_BACKLOG", 50)
    cap = Capture(tmp_path / "c.pcapng", snaplen=128)
    taps = {name: SocketTap() for name in ("rb01", "rb02")}
    for name, tap in taps.items():
        cap.add(name, "sent", tap, pcapng.LINKTYPE_RAW)
    everyone, only_rb02, slow = cap.subscribe(), cap.subscribe(["rb02"]), cap.subscribe()
    cap.stamp(4, 1.0)
    got_all, got_rb02 = b"", b""
    for k in range(40):
        taps["rb01" if k % 2 else "rb02"].tx.send(bytes([0x45]) + bytes(19) + bytes([k]))
        wait_until(lambda k=k: sum(i.packets for i in cap.interfaces) == k + 1)
        got_all += everyone.take() or b""
        got_rb02 += only_rb02.take() or b""
    for k in range(60):  # the slow reader never reads: past its backlog it is let go
        taps["rb01"].tx.send(bytes([0x45]) + bytes(20))
        wait_until(lambda k=k: sum(i.packets for i in cap.interfaces) == 41 + k)
        got_all += everyone.take() or b""
    wait_until(lambda: slow.gone)
    assert not everyone.gone and slow.take() is not None  # what it had queued, then the end
    assert slow.take() is None
    got_all += everyone.take() or b""
    cap.close()
    assert everyone.take() is None, "the end of the capture ends the reader"
    packets = pcapng.read(got_all)
    assert len(packets) == 100 and {p.interface for p in packets} == {"rb01:sent", "rb02:sent"}
    mine = pcapng.read(got_rb02)
    assert len(mine) == 20 and {p.interface for p in mine} == {"rb02:sent"}
    assert all(p.comment == "step=4 t=1.000" for p in packets + mine)
    on_disk = pcapng.read((tmp_path / "c.pcapng").read_bytes())
    assert len(on_disk) == 100, "the file has everything, whatever the readers did"


def test_nodes_captures_merge_into_one_file_with_their_own_stamps(tmp_path: Path) -> None:
    """A swarm's nodes each capture their robots with no file and forward the live blocks in
    pieces of any size; the master's capture takes them in (StreamReader, feed), one file."""
    master = Capture(tmp_path / "merged.pcapng", snaplen=128)
    nodes = {}
    for node, robot, step in (("n1", "rb01", 3), ("n2", "rb02", 7)):
        cap = Capture(None, snaplen=128)
        reader = cap.subscribe(backlog=0)  # as a node's agent forwards: never let go
        tap = SocketTap()
        cap.add(robot, "delivered", tap, pcapng.LINKTYPE_ETHERNET)
        cap.stamp(step, step * 0.25)
        nodes[node] = (cap, reader, tap, pcapng.StreamReader())
    for k in range(5000):  # more than a live reader's backlog: the forwarder keeps them all
        for _, _, tap, _ in nodes.values():
            tap.tx.send(bytes(14) + bytes([0x45]) + bytes(19) + k.to_bytes(2, "big"))
    for cap, reader, _, stream in nodes.values():
        wait_until(lambda cap=cap: cap.interfaces[0].packets == 5000, 30)
        cap.close()
        blob = b""
        while (more := reader.take()) is not None:
            blob += more
        for start in range(0, len(blob), 4099):  # cut anywhere, as a connection may
            master.feed(stream.feed(blob[start : start + 4099]))
    master.close()
    merged = pcapng.read((tmp_path / "merged.pcapng").read_bytes())
    assert {p.interface for p in merged} == {"rb01:delivered", "rb02:delivered"}
    assert len(merged) == 10000
    assert {p.comment for p in merged if p.interface == "rb01:delivered"} == {"step=3 t=0.750"}
    assert {p.comment for p in merged if p.interface == "rb02:delivered"} == {"step=7 t=1.750"}
    assert all(p.link_type == pcapng.LINKTYPE_ETHERNET for p in merged)
