"""The Map Manager's end of the management network: one TCP connection per robot.

Why TCP, one connection per robot: hardware messages must not be lost or reordered (the
management network is unshaped Ethernet in the thesis, section 4.3), and the per-step handshake
needs order — the frame of step k reaches a robot before anything of step k+1, and a robot's
report of step k tells the Map Manager that the robot is done with it. Lines of JSON frame the
stream, so one corrupted line is logged and dropped and the next line is read as usual. A
single-threaded selector serves every connection; a hundred small frames per step cost well
under a millisecond to write.

A robot that breaks the protocol once it has its settings (a line that does not decode, a
report in another robot's name, a second hello) or that has not reported for
:data:`SILENT_STEPS` steps in a row is *faulty*: :meth:`ManagementServer.take_faulty` names it
with what it sent, what was expected and at which step, and the Map Manager hands that to the
master in its report, which puts the robot out of the run (docs/spaces.md).
"""

from __future__ import annotations

import selectors
import socket
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from runespace.messages import (
    MAX_MESSAGE_BYTES,
    Hello,
    RobotManagementMessage,
    Settings,
    decode,
    encode,
    to_map_manager,
)
from runespace.protocol import PROTOCOL_VERSION

Log = Callable[..., None]  # JsonlLog.write

#: A robot that has not reported for this many steps in a row (each waited for up to the Map
#: Manager's report timeout) is faulty. More than the master's barrier timeout: a robot that is
#: merely slow misses its barrier first, and a silent one holds every step up by the timeout.
SILENT_STEPS = 3


@dataclass
class _Peer:
    sock: socket.socket
    robot: str | None = None
    buffer: bytearray = field(default_factory=bytearray)


class ManagementServer:
    """Accept the robots, send their settings and frames, collect their per-step reports."""

    def __init__(self, host: str, port: int, settings: dict[str, Settings], log: Log,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.log = log
        self.clock = clock
        self.listener = socket.create_server((host, port), reuse_port=False, backlog=256)
        self.listener.setblocking(False)
        self.selector = selectors.DefaultSelector()
        self.selector.register(self.listener, selectors.EVENT_READ, None)
        self.robots: dict[str, _Peer] = {}  # by robot id, once it said hello
        self.forgotten: set[str] = set()  # robots out of the run: never waited for again
        self._pending: list[RobotManagementMessage] = []
        self.step: int | None = None  # the step whose reports are being collected
        self._silent: dict[str, int] = {}  # robot → steps in a row it has not reported
        self._faulty: dict[str, str] = {}  # robot → how it broke the protocol, not yet taken
        self._found_faulty: set[str] = set()

    # -- connections ------------------------------------------------------------------------
    def accept_all(self, timeout_s: float) -> list[str]:
        """Wait until every robot of the scenario said hello (or the timeout); the missing."""
        deadline = self.clock() + timeout_s
        while self._missing() and self.clock() < deadline:
            self._poll(min(0.5, max(0.0, deadline - self.clock())))
        return sorted(self._missing())

    def _missing(self) -> set[str]:
        return set(self.settings) - set(self.robots) - self.forgotten

    def _accept(self) -> None:
        try:
            sock, _ = self.listener.accept()
        except BlockingIOError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(5.0)  # sends only; reads happen when the selector says so
        self.selector.register(sock, selectors.EVENT_READ, _Peer(sock))

    def _hello(self, peer: _Peer, hello: Hello) -> None:
        if hello.protocol != PROTOCOL_VERSION:
            said = "(none stated)" if hello.protocol is None else hello.protocol
            self.log("refused", source="management", robot=hello.id,
                     reason=f"speaks space protocol {said}; the Map Manager speaks "
                     f"{PROTOCOL_VERSION}", robot_protocol=hello.protocol,
                     protocol=PROTOCOL_VERSION)
            if hello.id in self.settings:
                self._fault(hello.id, f"at start: said hello in space protocol {said}; the "
                            f"Map Manager speaks {PROTOCOL_VERSION}")
            self._close(peer)
            return
        if (hello.id not in self.settings or hello.id in self.robots
                or hello.id in self.forgotten):
            self.log("dropped", source="management", reason=f"unexpected hello from {hello.id!r}")
            self._close(peer)
            return
        peer.robot = hello.id
        self.robots[hello.id] = peer
        self.send(hello.id, encode(self.settings[hello.id]))
        self.log("robot_connected", robot=hello.id)

    def _close(self, peer: _Peer) -> None:
        self.selector.unregister(peer.sock)
        peer.sock.close()
        if peer.robot and self.robots.get(peer.robot) is peer:
            del self.robots[peer.robot]
            self.log("robot_disconnected", robot=peer.robot)

    def forget(self, robot: str) -> None:
        """A robot out of the run: close its connection (it may still be open, e.g. a paused
        container's) and drop what it sent, so that :meth:`collect` no longer waits for it and
        a hello from it again is refused."""
        if robot in self.forgotten:
            return
        self.forgotten.add(robot)
        self._pending = [m for m in self._pending if m.id != robot]
        peer = self.robots.pop(robot, None)
        if peer is not None:
            self.selector.unregister(peer.sock)
            peer.sock.close()
        self.log("robot_forgotten", robot=robot, connected=peer is not None)

    # -- per step ---------------------------------------------------------------------------
    def send(self, robot: str, line: bytes) -> bool:
        peer = self.robots.get(robot)
        if peer is None:
            return False
        try:
            peer.sock.sendall(line + b"\n")
            return True
        except OSError as e:
            self.log("send_failed", robot=robot, why=str(e))
            self._close(peer)
            return False

    def collect(self, step: int, timeout_s: float
                ) -> tuple[list[RobotManagementMessage], list[str]]:
        """Reports until every connected robot closed ``step``; (reports, robots that did not)."""
        done: set[str] = set()
        self.step = step
        deadline = self.clock() + timeout_s
        reports: list[RobotManagementMessage] = []
        while True:
            for report in self._pending:
                reports.append(report)
                if report.step >= step:
                    done.add(report.id)
            self._pending.clear()
            waiting = set(self.robots) - done
            if not waiting or self.clock() >= deadline:
                self._count_silence(step, done, waiting)
                return reports, sorted(waiting)
            self._poll(max(0.0, deadline - self.clock()))

    def _count_silence(self, step: int, done: set[str], waiting: set[str]) -> None:
        for robot in done:
            self._silent.pop(robot, None)
        for robot in waiting:
            n = self._silent[robot] = self._silent.get(robot, 0) + 1
            if n >= SILENT_STEPS:
                self._fault(robot, f"step {step}: no report for {n} steps in a row (steps "
                            f"{step - n + 1}-{step}); expected one report per step")

    def _fault(self, robot: str | None, why: str) -> None:
        """``robot`` broke the protocol: for the master (first reason only) and the log."""
        if robot is None or robot in self.forgotten or robot in self._found_faulty:
            return  # once: the master puts it out at the next barrier
        self._found_faulty.add(robot)
        self._faulty[robot] = why
        self.log("faulty", robot=robot, step=self.step, reason=why)

    def take_faulty(self) -> dict[str, str]:
        """The robots found breaking the protocol since the last call, with why."""
        faulty, self._faulty = self._faulty, {}
        return faulty

    def _poll(self, timeout_s: float) -> None:
        for key, _ in self.selector.select(timeout_s):
            if key.data is None:
                self._accept()
            else:
                self._read(key.data)

    def _read(self, peer: _Peer) -> None:
        try:
            chunk = peer.sock.recv(1 << 16)
        except OSError:
            chunk = b""
        if not chunk:
            self._close(peer)
            return
        peer.buffer += chunk
        for line in _lines(peer):
            self._handle(peer, line)

    def _handle(self, peer: _Peer, line: bytes) -> None:
        message, why = decode(to_map_manager, line)
        if message is None:
            self.log("dropped", source="management", robot=peer.robot, reason=why,
                     bytes=len(line), step=self.step)
            self._fault(peer.robot, f"{self._at()}sent {_quote(line)}: {why}; expected a "
                        "report (Table 5.2)")
        elif isinstance(message, Hello):
            if peer.robot is None:
                self._hello(peer, message)
            else:
                self.log("dropped", source="management", robot=peer.robot,
                         reason="second hello", step=self.step)
                self._fault(peer.robot, f"{self._at()}sent a second hello; expected a report")
        elif message.id != peer.robot:
            self.log("dropped", source="management", robot=peer.robot,
                     reason=f"report for {message.id!r} on {peer.robot!r}'s connection",
                     step=self.step)
            self._fault(peer.robot, f"{self._at()}sent a report for {message.id!r}; expected "
                        f"its own ({peer.robot!r})")
        else:
            self._pending.append(message)

    def _at(self) -> str:
        return "at start: " if self.step is None else f"step {self.step}: "

    def close(self) -> None:
        for peer in list(self.robots.values()):
            self._close(peer)
        self.selector.close()
        self.listener.close()


def _quote(line: bytes, limit: int = 80) -> str:
    """What a robot sent, short enough to log and to put in a reason."""
    text = line[:limit].decode(errors="replace")
    return repr(text + ("…" if len(line) > limit else ""))


def _lines(peer: _Peer) -> Iterable[bytes]:
    """Complete lines out of the buffer; an over-long partial line is discarded."""
    while True:
        end = peer.buffer.find(b"\n")
        if end < 0:
            if len(peer.buffer) > MAX_MESSAGE_BYTES:
                yield bytes(peer.buffer[:256])  # logged as too large / malformed
                peer.buffer.clear()
            return
        line = bytes(peer.buffer[:end])
        del peer.buffer[: end + 1]
        if line.strip():
            yield line
