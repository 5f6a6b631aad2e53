"""ΔQ → shaping spec: the pure half of the shaper (no kernel here, so it is tested alone).

Nothing here touches the kernel. The backends turn these values into netlink messages, nft
rulesets and scheduler table entries; unit tests check them here.

Quantisation (what counts as "changed" between two steps, and what is applied):

* delay and jitter: 0.1 ms (stored as integer microseconds, multiples of 100 µs);
* loss: 0.1 % (stored as integer parts per million, multiples of 1,000 ppm);
* rate: 1 % steps on a log scale (``round(1.01 ** k)`` bit/s), from 8 kbit/s to 10 Gbit/s;
* a pair with no link (``DeltaQ.cut``: loss ≥ 1 or bandwidth ≤ 0) is one state, ``CUT``,
  whatever its other fields say.

A pair is reprogrammed only when its quantised value differs from the one last applied, so
a robot standing still costs nothing per step. Quantising before diffing (not after) also
keeps the applied value a pure function of the ΔQ, not of the history of previous steps.

Per-peer layout: the peers of one sender get HTB classes ``1:1 … 1:n`` in attach order;
under the netem backend, class ``1:m`` has the netem leaf ``(0x1000 + m):``. Classification
is by skb priority, which an nft map keyed on the destination address sets (a hash lookup per
packet, not a scan of a list).
"""

from __future__ import annotations

import ipaddress
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from channel.deltaq import DeltaQ

DELAY_QUANTUM_US = 100
LOSS_QUANTUM_PPM = 1_000
RATE_STEP = 1.01
MIN_RATE_BPS = 8_000
#: Rates are capped here (10 Gbit/s; far above any WLAN) so HTB's 32-bit byte rate always fits.
MAX_RATE_BPS = 10_000_000_000
#: Class minor numbers must stay below the netem leaf majors and HTB's 0xffff.
MAX_PEERS = 0x0FFF
HTB_MAJOR = 0x1
NETEM_MAJOR_BASE = 0x1000
#: Smallest frame the netem queue limit is sized for (bytes): Ethernet + IPv4 + UDP headers.
MIN_FRAME_BYTES = 64
#: Packets the netem queue holds beyond rate × delay, for the rate limiter's own backlog.
NETEM_BACKLOG_PACKETS = 1_000
PPM = 1_000_000
_LOSS_STEPS = PPM // LOSS_QUANTUM_PPM
_DELAY_STEPS_PER_MS = 1000 // DELAY_QUANTUM_US


@dataclass(frozen=True, slots=True)
class QuantisedDeltaQ:
    """ΔQ of one pair after quantisation; the unit the shaper compares and applies."""

    cut: bool
    rate_bps: int
    delay_us: int
    jitter_us: int
    loss_ppm: int

    @property
    def loss_percent(self) -> float:
        """Loss as netem wants it: percent (probability × 100)."""
        return 100.0 if self.cut else self.loss_ppm / 10_000

    @property
    def loss_probability(self) -> float:
        return 1.0 if self.cut else self.loss_ppm / PPM


CUT = QuantisedDeltaQ(cut=True, rate_bps=0, delay_us=0, jitter_us=0, loss_ppm=PPM)


_LOG_STEP = math.log(RATE_STEP)
#: The rate of step k of the log scale, for every step up to MAX_RATE_BPS.
RATE_OF_STEP = np.array([max(MIN_RATE_BPS, round(RATE_STEP**k))
                         for k in range(round(math.log(MAX_RATE_BPS) / _LOG_STEP) + 1)],
                        dtype=np.int64)


def rate_steps(bandwidth_bps: ArrayLike) -> NDArray[np.int64]:
    """The nearest step of the rate scale, for one rate or an array of them (the one rule both
    the per-pair and the whole-matrix quantisation use)."""
    clipped = np.clip(np.asarray(bandwidth_bps, dtype=np.float64), MIN_RATE_BPS, MAX_RATE_BPS)
    return np.rint(np.log(clipped) / _LOG_STEP).astype(np.int64)


def quantise_rate(bandwidth_bps: float) -> int:
    """Round a rate to the nearest 1 % step of the log scale, floored at MIN_RATE_BPS."""
    return int(RATE_OF_STEP[rate_steps(bandwidth_bps)])


def _reject(dq: DeltaQ) -> ValueError:
    for field in ("loss", "delay_ms", "jitter_ms", "bandwidth_bps"):
        value = getattr(dq, field)
        if not math.isfinite(value) and not (field == "bandwidth_bps" and value == math.inf):
            return ValueError(f"DeltaQ.{field} must be finite, got {value!r}")
        if value < 0 and field != "bandwidth_bps":
            return ValueError(f"DeltaQ.{field} must be ≥ 0, got {value!r}")
    return ValueError(f"invalid {dq!r}")


def quantise(dq: DeltaQ) -> QuantisedDeltaQ:
    """Quantise one ΔQ record (see the module docstring for the steps).

    This runs for every pair every step (11,990 pairs at 110 robots), so the common case is
    one combined range check and four roundings; the slow path only explains a bad value.
    """
    loss, delay, jitter, bandwidth = dq.loss, dq.delay_ms, dq.jitter_ms, dq.bandwidth_bps
    if not (0.0 <= loss < math.inf and 0.0 <= delay < math.inf and 0.0 <= jitter < math.inf):
        raise _reject(dq)
    if bandwidth != bandwidth:  # NaN
        raise _reject(dq)
    if loss >= 1.0 or bandwidth <= 0.0:
        return CUT
    loss_ppm = round(loss * _LOSS_STEPS) * LOSS_QUANTUM_PPM
    if loss_ppm >= PPM:
        return CUT
    return QuantisedDeltaQ(
        False,
        quantise_rate(bandwidth),
        round(delay * _DELAY_STEPS_PER_MS) * DELAY_QUANTUM_US,
        round(jitter * _DELAY_STEPS_PER_MS) * DELAY_QUANTUM_US,
        loss_ppm,
    )


@dataclass(frozen=True, slots=True)
class Peer:
    """One receiver of a sender: its address and its HTB class minor number."""

    peer_id: str
    ip: str
    minor: int
    classid: int = 0
    netem_handle: int = 0
    ip_packed: bytes = b""

    def __post_init__(self) -> None:
        object.__setattr__(self, "classid", (HTB_MAJOR << 16) | self.minor)
        object.__setattr__(self, "netem_handle", (NETEM_MAJOR_BASE + self.minor) << 16)
        object.__setattr__(self, "ip_packed", ipaddress.IPv4Address(self.ip).packed)


def layout_peers(peers: Mapping[str, str]) -> dict[str, Peer]:
    """Give every peer a class minor (1..n, in the mapping's order); check the addresses."""
    if len(peers) > MAX_PEERS:
        raise ValueError(f"at most {MAX_PEERS} peers per sender, got {len(peers)}")
    layout: dict[str, Peer] = {}
    seen: dict[str, str] = {}
    for minor, (peer_id, ip) in enumerate(peers.items(), start=1):
        try:
            addr = ipaddress.IPv4Address(ip)
        except ValueError as err:
            raise ValueError(f"peer {peer_id!r}: not an IPv4 address: {ip!r}") from err
        if addr.is_multicast or str(addr) == "255.255.255.255":
            raise ValueError(f"peer {peer_id!r}: {ip} is not a unicast address")
        if str(addr) in seen:
            raise ValueError(f"peers {seen[str(addr)]!r} and {peer_id!r} share address {ip}")
        seen[str(addr)] = peer_id
        layout[peer_id] = Peer(peer_id=peer_id, ip=str(addr), minor=minor)
    return layout


def shaping_spec(
    row: Mapping[str, DeltaQ], layout: Mapping[str, Peer]
) -> dict[str, QuantisedDeltaQ]:
    """The quantised ΔQ of every peer in ``row``; unknown peers are an error naming them."""
    unknown = [peer for peer in row if peer not in layout]
    if unknown:
        raise KeyError(f"ΔQ row names peers that were not attached: {sorted(unknown)[:5]}")
    spec: dict[str, QuantisedDeltaQ] = {}
    peer = ""
    try:
        for peer, dq in row.items():
            spec[peer] = quantise(dq)
    except ValueError as err:
        raise ValueError(f"peer {peer!r}: {err}") from err
    return spec


def changed(
    applied: Mapping[str, QuantisedDeltaQ], wanted: Mapping[str, QuantisedDeltaQ]
) -> dict[str, QuantisedDeltaQ]:
    """The entries of ``wanted`` that differ from what was last applied."""
    return {peer: q for peer, q in wanted.items() if applied.get(peer) != q}


# The functions below take one value or numpy arrays of them (the per-step path packs whole
# batches with them), so each rule is written once.


def netem_limits(cut: ArrayLike, rate_bps: ArrayLike, delay_us: ArrayLike,
                 jitter_us: ArrayLike) -> NDArray[np.int64]:
    """netem queue limit (packets) that covers rate × (delay + jitter) of minimum-size frames.

    Under HTB, netem is the class's only queue: it holds the packets waiting out their delay
    plus the rate limiter's backlog, so the limit is the first term plus NETEM_BACKLOG_PACKETS.
    """
    in_flight = (np.asarray(rate_bps) / 8 * (np.asarray(delay_us) + np.asarray(jitter_us))
                 / 1e6)
    limits = NETEM_BACKLOG_PACKETS + np.ceil(in_flight / MIN_FRAME_BYTES).astype(np.int64)
    return np.where(np.asarray(cut) != 0, NETEM_BACKLOG_PACKETS, limits)


def netem_limit(q: QuantisedDeltaQ) -> int:
    """:func:`netem_limits` of one quantised pair."""
    return int(netem_limits(q.cut, q.rate_bps, q.delay_us, q.jitter_us))


def htb_burst_bytes(rate_bps: ArrayLike) -> Any:
    """HTB burst as tc computes its default: one timer tick (1 ms) of rate plus an MTU."""
    return np.asarray(rate_bps, dtype=np.int64) // 8 // 1000 + 1600


def htb_quantum(rate_bps: ArrayLike) -> Any:
    """DRR quantum: rate/r2q (r2q = 10) clamped to [MTU, 200000] so HTB never warns."""
    return np.clip(np.asarray(rate_bps, dtype=np.int64) // 8 // 10, 1514, 200_000)


def htb_rates(cut: ArrayLike, rate_bps: ArrayLike) -> Any:
    """The HTB rate a pair gets: its rate, or the minimum for a cut pair (netem drops all)."""
    return np.where(np.asarray(cut) != 0, MIN_RATE_BPS, rate_bps)


def htb_rate_of(q: QuantisedDeltaQ) -> int:
    return int(htb_rates(q.cut, q.rate_bps))
