"""A capture: taps read on one thread, written as one pcapng section, stamped with the step.

The master opens a :class:`Capture` for a run that asks for one, adds two taps per captured
robot (``taps.py``), and tells it each step's number and emulated time (:meth:`stamp`); every
packet's comment then says which step's ΔQ it met (``step=K t=T``). The file is written as
the packets come, so a run that ends badly still leaves what was captured until then.
:meth:`subscribe` hands a live copy of the same blocks to a reader (the REST stream): a
reader that falls behind loses its copy, never the capture's.
"""

from __future__ import annotations

import os
import queue
import select
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from channel.capture import pcapng
from channel.capture.taps import Tap

#: Kinds of tap, in the order a robot's interfaces are written.
SENT, DELIVERED = "sent", "delivered"
KINDS = (SENT, DELIVERED)
LIVE_BACKLOG = 4096  # blocks a live reader may fall behind by before it is let go


@dataclass
class Interface:
    """One tap of the section: its number in the file, whose and which it is."""

    number: int
    space: str
    kind: str
    link_type: int
    tap: Tap | None  # None: fed from another capture (feed)
    packets: int = 0
    bytes: int = 0

    @property
    def name(self) -> str:
        return f"{self.space}:{self.kind}"


@dataclass
class Reader:
    """A live copy of a capture (:meth:`Capture.subscribe`)."""

    spaces: frozenset[str] | None
    blocks: queue.Queue[bytes | None] = field(default_factory=lambda: queue.Queue(LIVE_BACKLOG))
    gone: bool = False  # fell behind by LIVE_BACKLOG blocks: let go
    ended: bool = False  # the capture's end was taken

    def take(self) -> bytes | None:
        """Every block queued so far, joined (b"" when none); None once the capture ended,
        or once this reader was let go and has read what it had."""
        out = []
        while not self.ended:
            try:
                block = self.blocks.get_nowait()
            except queue.Empty:
                if self.gone and not out:  # let go, and all it had is read
                    return None
                return b"".join(out)
            if block is None:
                self.ended = True
            else:
                out.append(block)
        return b"".join(out) or None


class Capture:
    """Taps → one pcapng section at ``path`` (and to live readers), until :meth:`close`."""

    def __init__(self, path: Path | None, snaplen: int,
                 application: str = "rune-testbed") -> None:
        self.path, self.snaplen = path, snaplen
        # no file: only live readers (a swarm node's capture, which its agent forwards)
        self._file: BinaryIO | None = path.open("wb") if path is not None else None
        self._header = pcapng.section_header(application)
        self._emit(self._header)
        self.interfaces: list[Interface] = []
        self._by_fd: dict[int, Interface] = {}
        self._lock = threading.RLock()  # interfaces, readers and the file, against the thread
        self._readers: list[Reader] = []
        self._stamp = "step=-1 t=0.000"
        self._poll = select.poll()
        self._wake_r, self._wake_w = _pipe()
        self._poll.register(self._wake_r, select.POLLIN)
        self._stop = False
        self.cpu_s = 0.0  # the capture thread's own CPU time, for the cost it reports
        self._thread = threading.Thread(target=self._run, name="capture", daemon=True)
        self._thread.start()

    # -- set-up, from the master ---------------------------------------------------------------
    def add(self, space: str, kind: str, tap: Tap | None, link_type: int) -> Interface:
        """A tap from now on (None: its packets come through :meth:`feed`); its interface
        block is written before any of its packets."""
        if kind not in KINDS:
            raise ValueError(f"capture tap kind {kind!r}: not one of {KINDS}")
        with self._lock:
            iface = Interface(len(self.interfaces), space, kind, link_type, tap)
            block = pcapng.interface(iface.name, link_type, self.snaplen,
                                     f"{space}: what it {kind_phrase(kind)}")
            self._emit(block)
            self.interfaces.append(iface)
            if tap is not None:
                self._by_fd[tap.fileno()] = iface
                self._poll.register(tap.fileno(), select.POLLIN)
            for reader in self._readers:
                if reader.spaces is None or space in reader.spaces:
                    self._offer(reader, block)
        os.write(self._wake_w, b"x")  # a poll under way watches only what it was given
        return iface

    def stamp(self, step: int, t: float) -> None:
        """The step whose ΔQ is in force from now (a str swap: atomic for the thread)."""
        self._stamp = f"step={step} t={t:.3f}"

    # -- live readers --------------------------------------------------------------------------
    def subscribe(self, spaces: Iterable[str] | None = None,
                  backlog: int | None = None) -> Reader:
        """A live copy of the capture of ``spaces`` (all when None): its section header and
        interface blocks first, then each packet as it is written; None ends it. A reader
        ``backlog`` blocks behind (default ``LIVE_BACKLOG``) is let go; 0: never, for a reader
        that must get everything, as a swarm node's forwarding to the master."""
        reader = Reader(None if spaces is None else frozenset(spaces),
                        queue.Queue(LIVE_BACKLOG if backlog is None else backlog))
        with self._lock:
            self._offer(reader, self._header)
            # the interfaces the reader sees are renumbered from 0, in the order it gets them
            for iface in self.interfaces:
                if reader.spaces is None or iface.space in reader.spaces:
                    self._offer(reader, pcapng.interface(iface.name, iface.link_type,
                                                         self.snaplen))
            self._readers.append(reader)
        return reader

    def unsubscribe(self, reader: Reader) -> None:
        with self._lock:
            if reader in self._readers:
                self._readers.remove(reader)

    def _offer(self, reader: Reader, block: bytes) -> None:
        try:
            reader.blocks.put_nowait(block)
        except queue.Full:  # fallen behind: this reader goes, the capture goes on
            reader.gone = True

    # -- the thread ----------------------------------------------------------------------------
    def _run(self) -> None:
        started = time.thread_time()
        while not self._stop:
            for fd, _ in self._poll.poll(500):
                if fd == self._wake_r:
                    _drain(self._wake_r)
                    continue
                iface = self._by_fd.get(fd)
                if iface is not None and iface.tap is not None:
                    self._write(iface, iface.tap.read())
            self.cpu_s = time.thread_time() - started

    def _write(self, iface: Interface, packets: list[tuple[int, bytes, int]]) -> None:
        comment = self._stamp
        self._put(iface, [(ts, data, length, comment) for ts, data, length in packets])

    def _put(self, iface: Interface, packets: list[tuple[int, bytes, int, str]]) -> None:
        """Packets of one interface into the file and to the live readers that want it."""
        if not packets:
            return
        with self._lock:
            self._emit(b"".join(pcapng.packet(iface.number, ts, data, length, comment)
                                for ts, data, length, comment in packets))
            iface.packets += len(packets)
            iface.bytes += sum(p[2] for p in packets)
            live = [r for r in self._readers if r.spaces is None or iface.space in r.spaces]
            for reader in live:
                # a live reader's interface numbers are its own (subscribe)
                number = self._number_for(reader, iface)
                for ts, data, length, comment in packets:
                    self._offer(reader, pcapng.packet(number, ts, data, length, comment))
            self._readers = [r for r in self._readers if not r.gone]

    def _emit(self, blob: bytes) -> None:
        if self._file is not None:
            self._file.write(blob)

    def _number_for(self, reader: Reader, iface: Interface) -> int:
        if reader.spaces is None:
            return iface.number
        return sum(1 for i in self.interfaces[: iface.number] if i.space in reader.spaces)

    # -- packets taken elsewhere (a swarm node's capture) ---------------------------------------
    def feed(self, packets: Iterable[pcapng.Packet]) -> None:
        """Packets another capture took (their own stamps kept), each onto this section's
        interface of the same name (made on first sight: ``<space>:<kind>``)."""
        by_interface: dict[str, list[pcapng.Packet]] = {}
        for p in packets:
            by_interface.setdefault(p.interface, []).append(p)
        for name, group in by_interface.items():
            space, _, kind = name.rpartition(":")
            with self._lock:
                iface = next((i for i in self.interfaces if i.name == name), None)
            if iface is None:
                iface = self.add(space, kind, None, group[0].link_type)
            self._put(iface, sorted(((p.timestamp_ns, p.data, p.original_length, p.comment)
                                     for p in group), key=lambda p: p[0]))

    # -- the end -------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop reading, close every tap and the file, end every live reader."""
        self._stop = True
        os.write(self._wake_w, b"x")
        self._thread.join(5)
        for iface in self.interfaces:  # what is still queued in the sockets
            if iface.tap is not None:
                self._write(iface, iface.tap.read())
        with self._lock:
            if self._file is not None:
                self._file.close()
            for reader in self._readers:
                reader.blocks.put(None)
            self._readers = []
        for iface in self.interfaces:
            if iface.tap is not None:
                iface.tap.close()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def stats(self) -> dict:
        return {"interfaces": {i.name: {"packets": i.packets, "bytes": i.bytes}
                               for i in self.interfaces},
                "packets": sum(i.packets for i in self.interfaces),
                "bytes": sum(i.bytes for i in self.interfaces),
                "cpu_s": round(self.cpu_s, 3), "file": str(self.path) if self.path else None}


def kind_phrase(kind: str) -> str:
    return "sent, before any shaping" if kind == SENT else "was delivered, after shaping"


def _pipe() -> tuple[int, int]:
    r, w = os.pipe()
    os.set_blocking(r, False)
    return r, w


def _drain(fd: int) -> None:
    try:
        while os.read(fd, 64):
            pass
    except BlockingIOError:
        pass
