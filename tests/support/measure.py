"""Real packets through a shaped pair: RTT, loss and UDP throughput probes.

Fidelity is measured on packets, not by reading configuration back. A socket created while
the thread is inside a netns stays in that netns, so one process can run the sender in one
robot's namespace and the receiver in another's, on threads, without forking.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from channel.netns import entered_netns

#: SO_TIMESTAMPNS (asm-generic/socket.h); Python 3.11 has no name for it.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


def udp_socket(netns: str, ip: str, port: int, broadcast: bool = False) -> socket.socket:
    """A UDP socket bound to ``ip:port`` inside ``netns``."""
    with entered_netns(netns):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if broadcast:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        sock.bind((ip, port))
    return sock


@dataclass
class Sink:
    """A UDP receiver thread: counts datagrams and bytes, optionally echoes them back."""

    sock: socket.socket
    echo: bool = False
    packets: int = 0
    bytes: int = 0
    arrivals: list[tuple[float, int]] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> Sink:
        self.sock.settimeout(0.05)
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()
        return self

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            self.packets += 1
            self.bytes += len(data)
            self.arrivals.append((time.monotonic(), len(data)))
            if self.echo:
                self.sock.sendto(data, addr)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        self.sock.close()


@dataclass
class RttResult:
    sent: int
    rtt_ms: dict[int, float]
    send_time: dict[int, float]

    @property
    def received(self) -> int:
        return len(self.rtt_ms)

    @property
    def loss(self) -> float:
        return 1 - self.received / self.sent if self.sent else math.nan

    def median_ms(self) -> float:
        values = sorted(self.rtt_ms.values())
        return values[len(values) // 2] if values else math.nan


def _checksum(data: bytes) -> int:
    if len(data) % 2:
        data += b"\0"
    total = sum(struct.unpack(f"!{len(data) // 2}H", data))
    total = (total >> 16) + (total & 0xFFFF)
    total += total >> 16
    return ~total & 0xFFFF


def icmp_echo(ident: int, seq: int, size: int = 56) -> bytes:
    body = struct.pack("!HH", ident, seq) + b"\xab" * (size - 4)
    return struct.pack("!BBH", 8, 0, _checksum(struct.pack("!BBH", 8, 0, 0) + body)) + body


def icmp_socket(netns: str) -> socket.socket:
    """A raw ICMP socket in ``netns`` with kernel receive timestamps (SO_TIMESTAMPNS)."""
    with entered_netns(netns):
        sock = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_ICMP)
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    return sock


def _collect_replies(
    sock: socket.socket, ident: int, sent_at: dict[int, float], rtt: dict[int, float],
    done: threading.Event,
) -> None:  # fmt: skip
    """Receiver thread: echo replies for ``ident`` → RTT from the kernel's arrival stamp."""
    sock.settimeout(0.05)
    while not done.is_set():
        try:
            data, ancillary, _, _ = sock.recvmsg(2048, 64)
        except TimeoutError:
            continue
        header = (data[0] & 0x0F) * 4
        kind, _, _, rid, seq = struct.unpack_from("!BBHHH", data, header)
        if kind != 0 or rid != ident or seq not in sent_at:
            continue
        stamp = next((d for _, t, d in ancillary if t == SO_TIMESTAMPNS), None)
        arrived = time.time() if stamp is None else _timespec(stamp)
        rtt[seq] = (arrived - sent_at[seq]) * 1e3


def icmp_rtt_probe(
    sock: socket.socket,
    dst: str,
    count: int,
    interval_s: float,
    linger_s: float = 0.5,
    on_sent: Callable[[int], None] | None = None,
) -> RttResult:
    """Ping ``dst`` ``count`` times; the kernel answers (no user-space echo in the path) and
    stamps arrival (no receiver scheduling delay in the number). Times are CLOCK_REALTIME."""
    ident = (threading.get_ident() ^ time.monotonic_ns()) & 0xFFFF
    rtt: dict[int, float] = {}
    sent_at: dict[int, float] = {}
    done = threading.Event()
    thread = threading.Thread(
        target=_collect_replies, args=(sock, ident, sent_at, rtt, done), daemon=True
    )
    thread.start()
    start = time.monotonic()
    for seq in range(count):
        pause = start + seq * interval_s - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        packet = icmp_echo(ident, seq)
        sent_at[seq] = time.time()
        sock.sendto(packet, (dst, 0))
        if on_sent is not None:
            on_sent(seq)
    time.sleep(linger_s)
    done.set()
    thread.join(timeout=2)
    return RttResult(count, dict(rtt), sent_at)


def _timespec(raw: bytes) -> float:
    sec, nsec = struct.unpack("=qq", raw[:16])
    return sec + nsec / 1e9


def udp_blast(
    sock: socket.socket, dst: tuple[str, int], rate_bps: float, payload: int, duration_s: float
) -> int:
    """Send ``payload``-byte datagrams at ``rate_bps`` (payload bits) for ``duration_s``."""
    interval = payload * 8 / rate_bps
    data = b"\xa5" * payload
    start = time.monotonic()
    sent = 0
    while True:
        now = time.monotonic()
        if now - start >= duration_s:
            return sent
        due = start + sent * interval
        if due > now:
            time.sleep(min(due - now, 0.01))
            continue
        # a full queue is the shaper's doing; only what the receiver gets counts
        with contextlib.suppress(OSError):
            sock.sendto(data, dst)
        sent += 1


def throughput_bps(arrivals: list[tuple[float, int]], start: float, end: float) -> float:
    """Received payload bits per second in the window [start, end)."""
    total = sum(size for t, size in arrivals if start <= t < end)
    return total * 8 / (end - start)


def _binomial_pmf(n: int, k: int, p: float) -> float:
    if p <= 0.0 or p >= 1.0:
        return float(k == round(n * p))
    log = math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)
    return math.exp(log + k * math.log(p) + (n - k) * math.log1p(-p))


def binomial_acceptance(n: int, p: float, level: float = 0.99) -> tuple[int, int]:
    """Counts [lo, hi] holding ``level`` of Binomial(n, p): where a correct shaper's losses fall."""
    tail = (1 - level) / 2
    cdf = 0.0
    lo = hi = None
    for k in range(n + 1):
        cdf += _binomial_pmf(n, k, p)
        if lo is None and cdf > tail:
            lo = k
        if cdf >= 1 - tail:
            hi = k
            break
    return (lo or 0), (n if hi is None else hi)
