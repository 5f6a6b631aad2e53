"""The shaper's hot path in numpy: quantise whole ΔQ matrices, pack whole netlink batches.

At 110 robots a step is 11,990 pairs. Per-pair Python (a DeltaQ object, a quantise call, a
``struct.pack``) costs microseconds each and adds up to tens of milliseconds; here a step is a
handful of array operations per sender, and only the pairs whose quantised ΔQ changed are
packed. The packed bytes are exactly what the scalar builders in ``netlink.py`` and
``wire.py`` produce (the unit tests compare them byte for byte); quantisation agrees with
``spec.quantise`` (also tested).

A quantised pair is a row of ``FIELDS`` (int64): cut flag, rate (bit/s), delay (µs),
jitter (µs), loss (ppm). Cut rows are canonical (``CUT_ROW``), as in ``spec.CUT``.
"""

from __future__ import annotations

import numpy as np

from channel.shaper import netlink as nl
from channel.shaper.spec import (
    CUT,
    DELAY_QUANTUM_US,
    LOSS_QUANTUM_PPM,
    MIN_RATE_BPS,
    PPM,
    RATE_OF_STEP,
    QuantisedDeltaQ,
    htb_burst_bytes,
    htb_quantum,
    htb_rates,
    netem_limits,
    rate_steps,
)

FIELDS = ("cut", "rate_bps", "delay_us", "jitter_us", "loss_ppm")
CUT_ROW = np.array([1, 0, 0, 0, PPM], dtype=np.int64)


def as_row(q: QuantisedDeltaQ) -> tuple[int, int, int, int, int]:
    return (int(q.cut), q.rate_bps, q.delay_us, q.jitter_us, q.loss_ppm)


def from_row(row: np.ndarray) -> QuantisedDeltaQ:
    if row[0]:
        return CUT
    return QuantisedDeltaQ(False, int(row[1]), int(row[2]), int(row[3]), int(row[4]))


def quantise_arrays(
    loss: np.ndarray,
    delay_ms: np.ndarray,
    jitter_ms: np.ndarray,
    bandwidth_bps: np.ndarray,
    linked: np.ndarray | None = None,
) -> np.ndarray:
    """``spec.quantise`` over arrays of any (equal) shape → shape + (5,) int64.

    ``linked`` (bool, optional) marks pairs that have a link at all; False means cut.
    """
    loss, delay, jitter, bw = (
        np.asarray(a, dtype=np.float64) for a in (loss, delay_ms, jitter_ms, bandwidth_bps)
    )
    bad = ~((loss >= 0) & (delay >= 0) & (jitter >= 0) & np.isfinite(delay) & np.isfinite(jitter))
    bad |= np.isnan(bw) | ~np.isfinite(loss)
    if linked is not None:
        bad &= np.asarray(linked, dtype=bool)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"ΔQ at {where}: loss={loss[where]!r} delay_ms={delay[where]!r} "
            f"jitter_ms={jitter[where]!r} bandwidth_bps={bw[where]!r} (need finite, ≥ 0)"
        )
    finite_loss = np.where(np.isfinite(loss), loss, 1.0)
    loss_ppm = np.round(finite_loss * (PPM // LOSS_QUANTUM_PPM)).astype(np.int64)
    loss_ppm *= LOSS_QUANTUM_PPM
    cut = (finite_loss >= 1.0) | ~(bw > 0.0) | (loss_ppm >= PPM)
    if linked is not None:
        cut |= ~np.asarray(linked, dtype=bool)
    steps = 1000 // DELAY_QUANTUM_US
    out = np.empty((*loss.shape, 5), dtype=np.int64)
    out[..., 0] = cut
    out[..., 1] = RATE_OF_STEP[rate_steps(np.where(cut, MIN_RATE_BPS, bw))]
    out[..., 2] = np.round(np.where(cut, 0.0, delay) * steps).astype(np.int64) * DELAY_QUANTUM_US
    out[..., 3] = np.round(np.where(cut, 0.0, jitter) * steps).astype(np.int64) * DELAY_QUANTUM_US
    out[..., 4] = loss_ppm
    out[cut] = CUT_ROW
    return out


def row_htb_rates(q: np.ndarray) -> np.ndarray:
    """The HTB rate of each quantised row (``spec.htb_rates``)."""
    return htb_rates(q[:, 0], q[:, 1])


def row_netem_limits(q: np.ndarray) -> np.ndarray:
    """The netem queue limit of each quantised row (``spec.netem_limits``)."""
    return netem_limits(q[:, 0], q[:, 1], q[:, 2], q[:, 3])


_HDR = [("len", "<u4"), ("type", "<u2"), ("flags", "<u2"), ("seq", "<u4"), ("pid", "<u4"),
        ("family", "u1"), ("pad", "V3"), ("ifindex", "<i4"), ("handle", "<u4"),
        ("parent", "<u4"), ("info", "<u4")]  # fmt: skip
_SPEC = [("cell_log", "u1"), ("linklayer", "u1"), ("overhead", "<u2"), ("cell_align", "<i2"),
         ("mpu", "<u2"), ("rate", "<u4")]  # fmt: skip
HTB_CLASS = np.dtype(
    [*_HDR, ("kind_len", "<u2"), ("kind_type", "<u2"), ("kind", "S4"),
     ("opt_len", "<u2"), ("opt_type", "<u2"), ("parms_len", "<u2"), ("parms_type", "<u2"),
     *[("r_" + n, t) for n, t in _SPEC], *[("c_" + n, t) for n, t in _SPEC],
     ("buffer", "<u4"), ("cbuffer", "<u4"), ("quantum", "<u4"), ("level", "<u4"),
     ("prio", "<u4")]
)  # fmt: skip
NETEM = np.dtype(
    [*_HDR, ("kind_len", "<u2"), ("kind_type", "<u2"), ("kind", "S8"),
     ("opt_len", "<u2"), ("opt_type", "<u2"), ("latency", "<u4"), ("limit", "<u4"),
     ("loss", "<u4"), ("gap", "<u4"), ("duplicate", "<u4"), ("jitter", "<u4"),
     ("lat64_len", "<u2"), ("lat64_type", "<u2"), ("lat64", "<i8"),
     ("jit64_len", "<u2"), ("jit64_type", "<u2"), ("jit64", "<i8")]
)  # fmt: skip
UPDATE_ENTRY = np.dtype([("ip", "S4"), ("loss", ">u4"), ("delay", ">u4"), ("jitter", ">u4")])
MANY_ENTRY = np.dtype(
    [("slot", ">u2"), ("ip", "S4"), ("loss", ">u4"), ("delay", ">u4"), ("jitter", ">u4")]
)


def _header(arr: np.ndarray, msg_type: int, flags: int, ifindex: int, first_seq: int) -> None:
    arr["len"] = arr.dtype.itemsize
    arr["type"] = msg_type
    arr["flags"] = flags
    arr["seq"] = (first_seq + np.arange(len(arr))) & nl.U32_MAX
    arr["ifindex"] = ifindex


def htb_class_batch(
    ifindex: int | np.ndarray, classids: np.ndarray, rates_bps: np.ndarray, first_seq: int
) -> bytes:
    """HTB class *changes* (no ACK asked) for rates below 2³² bytes/s, as one buffer."""
    rates_bps = np.asarray(rates_bps, dtype=np.int64)
    rate_bytes = rates_bps // 8
    if (rate_bytes >= nl.U32_MAX).any():
        raise ValueError("rates of 2³² bytes/s or more need the scalar builder")
    arr = np.zeros(len(rate_bytes), dtype=HTB_CLASS)
    _header(arr, nl.RTM_NEWTCLASS, nl.NLM_F_REQUEST, ifindex, first_seq)
    arr["handle"] = classids
    arr["parent"] = np.asarray(classids, dtype=np.int64) & 0xFFFF0000
    arr["kind_len"], arr["kind_type"], arr["kind"] = 8, nl.TCA_KIND, b"htb\0"
    arr["opt_len"], arr["opt_type"] = 52, nl.TCA_OPTIONS
    arr["parms_len"], arr["parms_type"] = 48, nl.TCA_HTB_PARMS
    burst = htb_burst_bytes(rates_bps)
    ticks = np.minimum(
        burst * 1_000_000_000 // np.maximum(rate_bytes, 1) // nl.PSCHED_TICK_NS, nl.U32_MAX
    )
    for side in ("r_", "c_"):
        arr[side + "linklayer"] = nl.TC_LINKLAYER_ETHERNET
        arr[side + "rate"] = rate_bytes
    arr["buffer"] = arr["cbuffer"] = ticks
    arr["quantum"] = htb_quantum(rates_bps)
    return arr.tobytes()


def netem_batch(ifindex: int | np.ndarray, handles: np.ndarray, classids: np.ndarray,
                q: np.ndarray, first_seq: int) -> bytes:
    """netem leaf *changes* (no ACK asked) for quantised rows ``q``: the leaves ``handles``
    under the HTB classes ``classids`` (``spec.Peer``)."""
    arr = np.zeros(len(q), dtype=NETEM)
    _header(arr, nl.RTM_NEWQDISC, nl.NLM_F_REQUEST, ifindex, first_seq)
    arr["handle"] = handles
    arr["parent"] = classids
    arr["kind_len"], arr["kind_type"], arr["kind"] = 10, nl.TCA_KIND, b"netem\0\0\0"
    arr["opt_len"], arr["opt_type"] = 52, nl.TCA_OPTIONS
    delay_ns, jitter_ns = q[:, 2] * 1000, q[:, 3] * 1000
    arr["latency"] = np.minimum(delay_ns // nl.PSCHED_TICK_NS, nl.U32_MAX)
    arr["jitter"] = np.minimum(jitter_ns // nl.PSCHED_TICK_NS, nl.U32_MAX)
    arr["limit"] = row_netem_limits(q)
    prob = np.where(q[:, 0] != 0, 1.0, q[:, 4] / PPM)
    arr["loss"] = np.minimum(np.round(prob * nl.U32_MAX), nl.U32_MAX).astype(np.uint32)
    arr["lat64_len"], arr["lat64_type"], arr["lat64"] = 12, nl.TCA_NETEM_LATENCY64, delay_ns
    arr["jit64_len"], arr["jit64_type"], arr["jit64"] = 12, nl.TCA_NETEM_JITTER64, jitter_ns
    return arr.tobytes()


def update_entries(ips: np.ndarray, q: np.ndarray) -> bytes:
    """Scheduler table rows (``wire.ENTRY`` layout) for quantised rows ``q``."""
    arr = np.empty(len(q), dtype=UPDATE_ENTRY)
    arr["ip"] = ips
    arr["loss"] = q[:, 4]
    arr["delay"] = q[:, 2]
    arr["jitter"] = q[:, 3]
    return arr.tobytes()


def many_entries(slots: np.ndarray, ips: np.ndarray, q: np.ndarray) -> bytes:
    """Scheduler rows for several senders (``wire.MANY_ENTRY`` layout)."""
    arr = np.empty(len(q), dtype=MANY_ENTRY)
    arr["slot"] = slots
    arr["ip"] = ips
    arr["loss"] = q[:, 4]
    arr["delay"] = q[:, 2]
    arr["jitter"] = q[:, 3]
    return arr.tobytes()
