"""nfqueue backend: for kernels without sch_netem (this project's own machines).

Same ΔQ semantics per destination as the netem backend, split differently:

* rate: the kernel, an HTB class per peer (exactly as under netem, minus the leaf);
* delay, jitter, loss, cut: the user-space scheduler (``scheduler.py``), fed by one
  ``NFQUEUE`` rule per sender that queues what the nft table let through (a chain of the
  shaper's table; the rule is xtables' target, written over nfnetlink: ``nfnetlink.py``).

So a step's reprogram is mostly an in-memory table update in the scheduler (one unix-socket
``send`` for the whole step, which never blocks: the socket buffer holds many full
reprograms); only live pairs whose quantised rate changed touch HTB, over netlink.
``flush()`` waits until the scheduler has applied everything sent so far.

One scheduler process serves every robot; each robot gets a slot (a small integer) and its own
NFQUEUE, bound inside its netns (queue numbers are per netns, so all use ``QUEUE_NUM``).
"""

from __future__ import annotations

import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from channel.netns import NetnsError
from channel.shaper import nfnetlink, rules
from channel.shaper.base import KernelShaper, ShaperError
from channel.shaper.batch import CUT_ROW, many_entries, update_entries
from channel.shaper.neighbours import NeighbourTable
from channel.shaper.step import Attachment, Changes, HtbMoves
from channel.shaper.wire import CONTROL_BUFFER, MANY_HEAD, UPDATE_HEAD

QUEUE_NUM = 7301
#: The first answer also waits for the scheduler's interpreter to start, which on a loaded host
#: (a swarm node whose 33 robots boot at once, on 2 cores) took more than 10 s.
STARTUP_TIMEOUT_S = 60.0
#: Scheduler rows per control message (18 bytes each: well inside its 1 MiB receive buffer).
MANY_PER_MESSAGE = 32_768
SO_SNDBUFFORCE = 32


class SchedulerClient:
    """The master's end of the scheduler's control socket; starts the process."""

    def __init__(
        self, seed: int | None = None, realtime: bool = True, timeout_s: float = 10.0
    ) -> None:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            ours.setsockopt(socket.SOL_SOCKET, SO_SNDBUFFORCE, CONTROL_BUFFER)
        except OSError:
            ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, CONTROL_BUFFER)
        argv = [
            sys.executable,
            "-m",
            "channel.shaper.scheduler",
            "--control-fd",
            str(theirs.fileno()),
        ]
        if seed is not None:
            argv += ["--seed", str(seed)]
        if realtime:
            argv.append("--realtime")
        self.process = subprocess.Popen(argv, pass_fds=(theirs.fileno(),))
        theirs.close()
        self._sock = ours
        self._timeout = timeout_s
        self._answered = False  # until its first answer, the process may still be starting
        self._seq = 0

    def _send(self, message: bytes) -> None:
        try:
            self._sock.send(message)
        except OSError as err:
            raise ShaperError(
                f"user-space scheduler unreachable (pid {self.process.pid}): {err}"
            ) from err

    def _reply(self, kind: bytes, timeout_s: float) -> bytes:
        self._sock.settimeout(timeout_s)
        try:
            message = self._sock.recv(1 << 20)
        except TimeoutError as err:
            raise ShaperError(f"user-space scheduler did not answer within {timeout_s} s") from err
        finally:
            self._sock.settimeout(None)
        if not message:
            raise ShaperError(f"user-space scheduler exited (rc {self.process.poll()})")
        if message[:1] != kind:
            raise ShaperError(f"user-space scheduler answered {message[:1]!r}, expected {kind!r}")
        return message[1:]

    def _call(self, op: bytes, slot: int, tail: bytes = b"") -> None:
        self._send(op + struct.pack("!H", slot) + tail)
        timeout = self._timeout if self._answered else max(self._timeout, STARTUP_TIMEOUT_S)
        error = self._reply(op.lower(), timeout)[2:].decode()
        self._answered = True
        if error:
            raise ShaperError(f"user-space scheduler, slot {slot}: {error}")

    def attach(self, slot: int, netns: str, queue_num: int) -> None:
        self._call(b"A", slot, struct.pack("!H", queue_num) + netns.encode())

    def detach(self, slot: int) -> None:
        self._call(b"D", slot)

    def bind_medium(self, queue_num: int, netns: str) -> None:
        """The per-receiver medium's one queue, in the bridge's namespace (``medium.py``)."""
        self._call(b"B", queue_num, netns.encode())

    def add_port(self, slot: int, ifindex: int) -> None:
        """A medium sender: frames in from bridge port ``ifindex`` are ``slot``'s."""
        self._call(b"P", slot, struct.pack("!I", ifindex))

    def update(self, slot: int, entries: bytes, count: int) -> None:
        """Hand the scheduler ``count`` packed table rows (``wire.ENTRY``); never waits."""
        self._seq += 1
        self._send(UPDATE_HEAD.pack(b"U", slot, self._seq, count) + entries)

    def update_many(self, slots: np.ndarray, ips: np.ndarray, rows: np.ndarray) -> None:
        """One step's rows for many senders, in as few messages as fit; never waits."""
        for start in range(0, len(rows), MANY_PER_MESSAGE):
            part = slice(start, start + MANY_PER_MESSAGE)
            entries = many_entries(slots[part], ips[part], rows[part])
            self._send(MANY_HEAD.pack(b"M", len(rows[part])) + entries)

    def check_alive(self) -> None:
        """ShaperError if the scheduler process has exited: without it the experiment network
        passes nothing (no ``--queue-bypass``), so a run must stop rather than go on blind."""
        rc = self.process.poll()
        if rc is not None:
            how = f"killed by signal {-rc}" if rc < 0 else f"exit status {rc}"
            raise ShaperError(f"the nfqueue shaper's user-space scheduler "
                              f"(channel.shaper.scheduler, pid {self.process.pid}) has exited "
                              f"({how}); the experiment network passes nothing without it")

    def fence(self, timeout_s: float) -> None:
        self._seq += 1
        self._send(b"S" + struct.pack("!I", self._seq))
        deadline = time.monotonic() + timeout_s
        while True:
            reply = self._reply(b"s", max(0.001, deadline - time.monotonic()))
            if struct.unpack("!I", reply[:4])[0] == self._seq:
                return

    def stats(self) -> dict[str, dict[str, float]]:
        import json

        self._send(b"T")
        return json.loads(self._reply(b"t", self._timeout))

    def close(self) -> None:
        self._sock.close()
        try:
            self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


class NfqueueShaper(KernelShaper):
    """HTB for rate, the user-space scheduler on NFQUEUE for delay, jitter and loss."""

    name = "nfqueue"

    def __init__(
        self,
        scheduler: Callable[[], SchedulerClient] = SchedulerClient,
        queue_num: int = QUEUE_NUM,
        neighbours: NeighbourTable | None = None,
    ) -> None:
        super().__init__(neighbours)
        self._new_scheduler = scheduler
        self._scheduler: SchedulerClient | None = None
        self._queue_num = queue_num
        self._slots: dict[str, int] = {}
        self._next_slot = 0

    @property
    def scheduler(self) -> SchedulerClient:
        if self._scheduler is None:
            self._scheduler = self._new_scheduler()
        return self._scheduler

    def _setup(self, att: Attachment) -> None:
        slot = self._next_slot
        self._next_slot += 1
        self.scheduler.attach(slot, att.netns.path, self._queue_num)
        self._slots[att.node_id] = slot
        att.undo.append(lambda: self._release_slot(att))
        cut = np.tile(CUT_ROW, (len(att.peer_ids), 1))
        self.scheduler.update(slot, update_entries(att.ips, cut), len(cut))
        self._add_queue_rule(att)

    def _add_queue_rule(self, att: Attachment) -> None:
        """The queue chain (nft, in-process) and its one rule (nfnetlink): both in the
        shaper's table, so they go when the table does (``KernelShaper._delete_nft``)."""
        self._run(att, ["nft", "-f", "-"], rules.nft_queue_chain(att.node_id, att.ifname))
        try:
            att.netns.nfnetlink(
                nfnetlink.queue_rule(rules.NFT_FAMILY, rules.NFT_TABLE, rules.NFT_QUEUE_CHAIN,
                                     self._queue_num),
                f"add NFQUEUE {self._queue_num} rule")
        except NetnsError as err:
            raise ShaperError(f"node {att.node_id}: {err}") from err

    def _release_slot(self, att: Attachment) -> None:
        slot = self._slots.pop(att.node_id, None)
        if slot is not None and self._scheduler is not None:
            self._scheduler.detach(slot)

    def _program(self, changes: Changes) -> None:
        """Delay/jitter/loss: one scheduler message for the step; moved live rates: HTB."""
        slots = np.array([self._slots[a.node_id] for a in changes.atts], dtype=np.int64)
        ips = changes.gather([a.ips for a in changes.atts])
        self.scheduler.update_many(slots[changes.owner], ips, changes.rows)
        old = changes.gather([a.htb_rate for a in changes.atts])
        moved = (changes.rows[:, 0] == 0) & (changes.rows[:, 1] != old)
        if not moved.any():
            return
        htb = HtbMoves.of(changes, moved, changes.rows[:, 1])
        batches = []
        for k in htb.senders():

            def describe(seq: int, k: int = k) -> tuple[str, ...]:
                return htb.describe(k, seq) or ("change htb class, message", str(seq))

            batches.append((changes.atts[k], htb.part(k), describe))
            htb.commit(k)
        self._send_batches(batches)

    def _check_alive(self) -> None:
        if self._scheduler is not None:
            self._scheduler.check_alive()

    def flush(self, timeout_s: float = 1.0) -> None:
        if self._scheduler is not None:
            self.scheduler.fence(timeout_s)

    def stats(self, node_id: str) -> dict[str, float]:
        """The scheduler's counters for one sender (passed, dropped, unknown, max_late_ms)."""
        slot = self._slots[self._node(node_id).node_id]
        return self.scheduler.stats().get(str(slot), {})

    def close(self, namespaces_going: bool = False) -> None:
        try:
            super().close(namespaces_going)
        finally:
            if self._scheduler is not None:
                self._scheduler.close()
                self._scheduler = None
