"""A robot's two sockets: TCP to the Map Manager (management), UDP to its neighbours (experiment).

In ``runespace`` (not the robot's package) because every robot needs them, the project's own and
one written against the SDK (:mod:`runespace.sdk`).

Management: one TCP connection, lines of JSON (:mod:`runespace.messages` explains why). After
release k the robot blocks until the Map Manager's frame of step k arrives; that frame is the
robot's view of its hardware at t_k.

Experiment: one UDP socket bound to the robot's experiment address. Datagrams to a neighbour go
to the address that detect-neighbourhood gave, so the ΔQ the master shapes on this robot's
egress is what they meet. Every datagram carries a sequence number per receiver; the receiver
counts a gap as lost and a late arrival as reordered (and no longer lost). The socket is drained
without blocking once per step: everything that arrived before the robot's step is processed in
that step. Anything that does not decode is logged with its source and dropped.
"""

from __future__ import annotations

import socket
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from runespace.messages import (
    MAX_MESSAGE_BYTES,
    HardwareFrame,
    Hello,
    RobotApplicationMessage,
    RobotManagementMessage,
    Settings,
    application,
    decode,
    encode,
    to_robot,
)
from runespace.protocol import PROTOCOL_VERSION

Log = Callable[..., None]


class ManagementLink:
    """The robot's connection to the Map Manager."""

    def __init__(self, sock: socket.socket, robot: str, log: Log) -> None:
        self.sock = sock
        self.robot = robot
        self.log = log
        self._buffer = bytearray()

    @classmethod
    def connect(cls, host: str, port: int, robot: str, log: Log, timeout_s: float = 120.0,
                clock: Callable[[], float] = time.monotonic) -> ManagementLink:
        """Connect (the Map Manager may not listen yet: retry) and say hello."""
        deadline = clock() + timeout_s
        while True:
            try:
                sock = socket.create_connection((host, port), timeout=5.0)
                break
            except OSError:
                if clock() > deadline:
                    raise
                time.sleep(0.2)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        link = cls(sock, robot, log)
        link.send(encode(Hello(id=robot, protocol=PROTOCOL_VERSION)))
        return link

    def send(self, line: bytes) -> None:
        self.sock.sendall(line + b"\n")

    def report(self, step: int, trajectory: list[list[float]] | None) -> None:
        self.send(encode(RobotManagementMessage(id=self.robot, step=step, trajectory=trajectory)))

    def next_message(self, timeout_s: float) -> Settings | HardwareFrame | None:
        """The next well-formed message (malformed lines are logged and skipped); None: timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            end = self._buffer.find(b"\n")
            if end >= 0:
                line = bytes(self._buffer[:end])
                del self._buffer[: end + 1]
                message, why = decode(to_robot, line)
                if message is not None:
                    return message  # type: ignore[return-value]
                self.log("dropped", source="management", reason=why, bytes=len(line))
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.sock.settimeout(left)
            try:
                chunk = self.sock.recv(1 << 16)
            except TimeoutError:
                return None
            if not chunk:
                raise ConnectionError("the Map Manager closed the management connection")
            self._buffer += chunk
            if len(self._buffer) > 64 * MAX_MESSAGE_BYTES and b"\n" not in self._buffer:
                self._buffer.clear()

    def settings(self, timeout_s: float) -> Settings:
        while True:
            message = self.next_message(timeout_s)
            if message is None:
                raise TimeoutError("no settings from the Map Manager")
            if isinstance(message, Settings):
                return message
            self.log("dropped", source="management", reason="frame before settings")

    def frame(self, step: int, timeout_s: float) -> HardwareFrame | None:
        """The Map Manager's frame of ``step`` (older ones are skipped; None: timeout)."""
        while True:
            message = self.next_message(timeout_s)
            if message is None or (isinstance(message, HardwareFrame) and message.step >= step):
                return message  # type: ignore[return-value]
            self.log("dropped", source="management", reason=f"stale or unexpected "
                     f"{message.kind} (step {getattr(message, 'step', '-')}, want {step})")

    def close(self) -> None:
        self.sock.close()


@dataclass
class PeerCount:
    highest: int = -1  # highest sequence number seen
    received: int = 0
    lost: int = 0
    reordered: int = 0


@dataclass
class StepTraffic:
    """Messages of one step, per peer (only peers with something to count appear)."""

    sent: Counter = field(default_factory=Counter)
    received: Counter = field(default_factory=Counter)
    lost: Counter = field(default_factory=Counter)
    dropped: int = 0


class ApplicationSocket:
    """UDP on the experiment network: send to neighbours, drain what arrived, count losses."""

    def __init__(self, ip: str, port: int, log: Log) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((ip, port))
        self.sock.setblocking(False)
        self.port = port
        self.log = log
        self.next_seq: Counter = Counter()  # per receiver
        self.peers: dict[str, PeerCount] = {}
        self.traffic = StepTraffic()

    def send(self, to: dict[str, str], message: RobotApplicationMessage) -> None:
        """``message`` to every peer of ``to`` (name → address), each with its next sequence
        number. Encoded once: only ``seq`` differs between the datagrams, and it is spliced in
        (ids and numbers hold no ``"``, so ``"seq":`` occurs once in the JSON)."""
        head, _, tail = encode(message).partition(b'"seq":%d' % message.seq)
        for peer, ip in to.items():
            data = b'%s"seq":%d%s' % (head, self.next_seq[peer], tail)
            self.next_seq[peer] += 1
            try:
                self.sock.sendto(data, (ip, self.port))
                self.traffic.sent[peer] += 1
            except OSError as e:
                self.log("send_failed", peer=peer, ip=ip, why=str(e))

    def drain(self) -> list[RobotApplicationMessage]:
        """Every datagram waiting now, decoded; the malformed are logged and dropped."""
        out = []
        while True:
            try:
                data, source = self.sock.recvfrom(MAX_MESSAGE_BYTES + 1)
            except BlockingIOError:
                return out
            except OSError as e:  # e.g. ICMP errors surfacing on a UDP socket
                self.log("receive_error", why=str(e))
                continue
            message, why = decode(application, data)
            if message is None:
                self.traffic.dropped += 1
                self.log("dropped", source=f"{source[0]}:{source[1]}", reason=why,
                         bytes=len(data))
                continue
            self._count(message)  # type: ignore[arg-type]
            out.append(message)

    def _count(self, m: RobotApplicationMessage) -> None:
        c = self.peers.setdefault(m.id, PeerCount())
        c.received += 1
        self.traffic.received[m.id] += 1
        if m.seq > c.highest:
            gap = m.seq - c.highest - 1
            c.lost += gap
            if gap:
                self.traffic.lost[m.id] += gap
            c.highest = m.seq
        else:  # late: it was counted lost when a later one came
            c.reordered += 1
            c.lost -= 1
            self.traffic.lost[m.id] -= 1

    def take_traffic(self) -> StepTraffic:
        traffic, self.traffic = self.traffic, StepTraffic()
        return traffic

    def close(self) -> None:
        self.sock.close()
