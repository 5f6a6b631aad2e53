"""User-space packet scheduler for kernels without sch_netem: delay, jitter and loss per pair.

Run as ``python -m channel.shaper.scheduler --control-fd N``; the nfqueue backend starts it.

Why a separate process (not threads in the master): the scheduler runs Python code for every
packet every robot sends. In the master's process that code would hold the GIL against the
master's step loop (ΔQ model, barrier); in its own process it runs on the other core, and the
master's only cost per step is one ``send`` per changed robot on a unix socket whose buffer
is large enough that it never blocks. If the scheduler dies, the socket breaks and the next
``apply`` raises; the kernel drops queued traffic (no ``--queue-bypass``), so a broken shaper
never looks like a perfect network.

One process serves every namespace: for each robot it ``setns()``s into the robot's netns,
opens an NFQUEUE netlink socket there (the socket stays bound to that netns), and returns.
The per-receiver medium (``medium.py``) binds one queue instead, in the bridge's namespace:
there a frame's pair is its bridge ports (the sender's port → a slot; the receiver's port's
ifindex, four bytes, where a robot's queue has the destination address), so the same
``DelayLine`` serves both.
All queues, the control socket and a timer heap are multiplexed with ``select`` (microsecond
timeouts; epoll's are milliseconds).

Per-pair semantics (``DelayLine``): a packet is lost with the pair's loss probability;
otherwise it is released after ``delay + U(−jitter, +jitter)`` (clipped at 0; netem's default
jitter distribution), but never before the previous packet of the same pair, so a pair never
reorders (802.11 delivers in order; netem with jitter would reorder). Cut pairs drop all.
The rate is not done here: the kernel's HTB class for the pair does it after reinjection.

Control protocol: ``wire.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import os
import select
import socket
import struct
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from channel.shaper.wire import CONTROL_BUFFER, decode_many, decode_update

PPM = 1_000_000
#: Packets a queue may hold in the kernel while the scheduler delays them.
QUEUE_MAXLEN = 16_384
#: Bytes of each packet copied to user space: the IPv4 header is all the scheduler reads.
COPY_RANGE = 20
#: The medium's queue among the robots' (slots are u16, so this is never one of theirs).
MEDIUM = -1


@dataclass(slots=True)
class PairState:
    loss_ppm: int
    delay_s: float
    jitter_s: float
    last_release: float = 0.0


@dataclass(slots=True)
class Counters:
    passed: int = 0
    dropped: int = 0
    unknown: int = 0
    max_late_ms: float = 0.0


class DelayLine:
    """Per-(sender slot, destination) delay/jitter/loss decisions; pure given clock and RNG."""

    def __init__(self, rng: np.random.Generator, batch: int = 4096) -> None:
        self._rng = rng
        self._batch = batch
        self._uniform = rng.random(batch)
        self._next = 0
        self.pairs: dict[int, dict[bytes, PairState]] = {}
        self.counters: dict[int, Counters] = {}

    def _draw(self) -> float:
        if self._next >= self._batch:
            self._uniform = self._rng.random(self._batch)
            self._next = 0
        value = float(self._uniform[self._next])
        self._next += 1
        return value

    def add_slot(self, slot: int) -> None:
        self.pairs[slot] = {}
        self.counters[slot] = Counters()

    def remove_slot(self, slot: int) -> None:
        self.pairs.pop(slot, None)
        self.counters.pop(slot, None)

    def update(self, slot: int, entries: Iterable[tuple[bytes, int, int, int]]) -> None:
        """Set (ip, loss_ppm, delay_us, jitter_us) for some pairs of ``slot``; keep FIFO order."""
        table = self.pairs[slot]
        for ip, loss_ppm, delay_us, jitter_us in entries:
            old = table.get(ip)
            state = PairState(loss_ppm, delay_us / 1e6, jitter_us / 1e6)
            if old is not None:
                state.last_release = old.last_release
            table[ip] = state

    def update_many(self, entries: Iterable[tuple[int, bytes, int, int, int]]) -> None:
        """``update`` for entries of several slots (slot, ip, loss_ppm, delay_us, jitter_us)."""
        pairs = self.pairs
        for slot, ip, loss_ppm, delay_us, jitter_us in entries:
            table = pairs.get(slot)
            if table is None:
                continue
            old = table.get(ip)
            if old is None:
                table[ip] = PairState(loss_ppm, delay_us / 1e6, jitter_us / 1e6)
            else:
                old.loss_ppm, old.delay_s, old.jitter_s = loss_ppm, delay_us / 1e6, jitter_us / 1e6

    def admit(self, slot: int, dst: bytes, now: float) -> float | None:
        """Release time of a packet from ``slot`` to ``dst`` arriving at ``now``; None: drop."""
        counters = self.counters[slot]
        state = self.pairs[slot].get(dst)
        if state is None:
            counters.unknown += 1
            return None
        if state.loss_ppm >= PPM or (state.loss_ppm and self._draw() * PPM < state.loss_ppm):
            counters.dropped += 1
            return None
        delay = state.delay_s
        if state.jitter_s:
            delay += (2.0 * self._draw() - 1.0) * state.jitter_s
        release = max(now + max(delay, 0.0), state.last_release)
        state.last_release = release
        counters.passed += 1
        return release


@dataclass
class Held:
    """Packets waiting for their release time, ordered by (time, arrival)."""

    heap: list[tuple[float, int, int, Any]] = field(default_factory=list)
    count: int = 0

    def push(self, release: float, slot: int, packet: Any) -> None:
        self.count += 1
        heapq.heappush(self.heap, (release, self.count, slot, packet))

    def next_time(self) -> float | None:
        return self.heap[0][0] if self.heap else None

    def pop_due(self, now: float) -> list[tuple[float, int, Any]]:
        due = []
        while self.heap and self.heap[0][0] <= now:
            release, _, slot, packet = heapq.heappop(self.heap)
            due.append((release, slot, packet))
        return due


class Scheduler:
    """The process: control socket, one NFQUEUE per attached netns, the held-packet heap."""

    def __init__(
        self,
        control: socket.socket,
        line: DelayLine,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.control = control
        self.line = line
        self.clock = clock
        self.held = Held()
        self.queues: dict[int, Any] = {}
        self.fds: dict[int, int] = {}
        # The queues' sockets (one per robot namespace: past FD_SETSIZE at a few hundred
        # robots) sit in one epoll, whose own descriptor select waits on beside the control
        # socket: select's timeout is in µs, epoll's and poll's in ms.
        self._epoll = select.epoll()
        #: the medium's sender ports: bridge port ifindex → slot
        self.ports: dict[int, int] = {}

    def _bind_medium(self, queue_num: int, netns_path: str) -> None:
        """The medium's one queue, in the bridge's namespace: every frame a robot port sends
        to another port, each flooded copy on its own (``medium.py``)."""
        from netfilterqueue import NetfilterQueue

        from channel.netns import entered_netns

        if MEDIUM in self.queues:
            raise ValueError("the medium's queue is already bound")
        ports, line, held, clock = self.ports, self.line, self.held, self.clock

        def on_frame(packet: Any) -> None:
            slot = ports.get(packet.physindev)
            if slot is None:  # not from a robot's port (or no longer)
                packet.drop()
                return
            now = clock()
            release = line.admit(slot, packet.physoutdev.to_bytes(4, "big"), now)
            if release is None:
                packet.drop()
            elif release <= now:
                packet.accept()
            else:
                held.push(release, slot, packet)

        with entered_netns(netns_path):
            queue = NetfilterQueue()
            queue.bind(queue_num, on_frame, max_len=QUEUE_MAXLEN, range=COPY_RANGE)
        self.queues[MEDIUM] = queue
        self._watch(queue.get_fd(), MEDIUM)

    def _add_port(self, slot: int, ifindex: int) -> None:
        if slot in self.line.pairs:
            raise ValueError(f"slot {slot} already attached")
        self.line.add_slot(slot)
        self.ports[ifindex] = slot

    def _remove_port(self, slot: int) -> None:
        for ifindex in [i for i, s in self.ports.items() if s == slot]:
            del self.ports[ifindex]  # in place: the medium's callback holds this dict
        self.held.heap = [h for h in self.held.heap if h[2] != slot]
        heapq.heapify(self.held.heap)
        self.line.remove_slot(slot)

    def _bind(self, slot: int, queue_num: int, netns_path: str) -> None:
        from netfilterqueue import NetfilterQueue

        from channel.netns import entered_netns

        if slot in self.queues:
            raise ValueError(f"slot {slot} already attached")
        with entered_netns(netns_path):
            queue = NetfilterQueue()  # its netlink socket is created here, in the robot's netns
            queue.bind(queue_num, self._callback(slot), max_len=QUEUE_MAXLEN, range=COPY_RANGE)
        self.line.add_slot(slot)
        self.queues[slot] = queue
        self._watch(queue.get_fd(), slot)

    def _watch(self, fd: int, slot: int) -> None:
        self.fds[fd] = slot
        self._epoll.register(fd, select.EPOLLIN)

    def _callback(self, slot: int) -> Callable[[Any], None]:
        def on_packet(packet: Any) -> None:
            now = self.clock()
            release = self.line.admit(slot, packet.get_payload()[16:20], now)
            if release is None:
                packet.drop()
            elif release <= now:
                packet.accept()
            else:
                self.held.push(release, slot, packet)

        return on_packet

    def _unbind(self, slot: int) -> None:
        if slot not in self.queues:  # a medium port: its frames come through the one queue
            self._remove_port(slot)
            return
        queue = self.queues.pop(slot)
        for fd in [fd for fd, s in self.fds.items() if s == slot]:
            del self.fds[fd]
            self._epoll.unregister(fd)
        if slot == MEDIUM:
            for port_slot in set(self.ports.values()):
                self._remove_port(port_slot)
        else:
            self._remove_port(slot)
        queue.unbind()

    def _reply(self, kind: bytes, slot: int, error: str) -> None:
        self.control.send(kind + struct.pack("!H", slot) + error.encode())

    def handle_control(self, message: bytes) -> bool:
        """Apply one control message; False when the process should end."""
        op = message[:1]
        if not op:
            return False
        if op == b"M":
            self.line.update_many(decode_many(message))
        elif op == b"U":
            slot, _, entries = decode_update(message)
            if slot in self.line.pairs:
                self.line.update(slot, entries)
        elif op == b"A":
            slot, queue_num = struct.unpack_from("!HH", message, 1)
            self._guarded(b"a", slot, lambda: self._bind(slot, queue_num, message[5:].decode()))
        elif op == b"B":
            (queue_num,) = struct.unpack_from("!H", message, 1)
            self._guarded(b"b", 0xFFFF, lambda: self._bind_medium(queue_num,
                                                                  message[3:].decode()))
        elif op == b"P":
            slot, ifindex = struct.unpack_from("!HI", message, 1)
            self._guarded(b"p", slot, lambda: self._add_port(slot, ifindex))
        elif op == b"D":
            (slot,) = struct.unpack_from("!H", message, 1)
            self._guarded(b"d", slot, lambda: self._unbind(slot))
        elif op == b"S":
            self.control.send(b"s" + message[1:5])
        elif op == b"T":
            stats = {str(s): asdict(c) for s, c in self.line.counters.items()}
            self.control.send(b"t" + json.dumps(stats).encode())
        else:
            raise ValueError(f"unknown control message {op!r}")
        return True

    def _guarded(self, kind: bytes, slot: int, action: Callable[[], None]) -> None:
        try:
            action()
        except Exception as err:  # reported to the master, which raises it there
            self._reply(kind, slot, f"{type(err).__name__}: {err}")
        else:
            self._reply(kind, slot, "")

    def release_due(self) -> None:
        now = self.clock()
        for release, slot, packet in self.held.pop_due(now):
            counters = self.line.counters.get(slot)
            if counters is None:
                continue
            counters.max_late_ms = max(counters.max_late_ms, (now - release) * 1e3)
            packet.accept()

    def run(self) -> None:
        """Serve until the control socket closes; then unbind every queue."""
        try:
            while self._step():
                pass
        finally:
            for slot in list(self.queues):
                self._unbind(slot)

    def _step(self) -> bool:
        due = self.held.next_time()
        timeout = None if due is None else max(0.0, due - self.clock())
        readable, _, _ = select.select([self.control, self._epoll], [], [], timeout)
        if self.control in readable and not self._drain_control():
            return False
        if self._epoll in readable:
            for fd, _ in self._epoll.poll(0):
                if fd in self.fds:
                    self.queues[self.fds[fd]].run(block=False)
        self.release_due()
        return True

    def _drain_control(self) -> bool:
        while True:
            try:
                message = self.control.recv(1 << 20, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return True
            if not self.handle_control(message):
                return False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--control-fd", type=int, required=True)
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--realtime", action="store_true", help="SCHED_FIFO priority 10")
    args = parser.parse_args(argv)
    control = socket.socket(fileno=args.control_fd)
    control.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, CONTROL_BUFFER)
    if args.realtime:
        # real-time priority helps timing; it is not required
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    Scheduler(control, DelayLine(np.random.default_rng(args.seed))).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
