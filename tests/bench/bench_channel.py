"""Benchmark of one ΔQ model step (channel.WlanModel.step), the master's per-250-ms work.

Robots move at walking speed in a 200 m × 200 m field with the outdoor preset (α 3.32,
σ 2 dB, range ≈ 100 m, so half the pairs are in reach). Reports the median wall-clock time
of a step for 110 nodes without and with interference, and for 500 nodes with interference
(QOMET's default; 500 nodes without it, and with it over the pairs in reach only, as the
master steps, go on comment lines). CPU time of the same steps is
printed too, since other processes on a shared machine inflate wall-clock figures.
The last line is machine-readable:

    channel: n=110 pairs=11990 median_ms=<x> interference_median_ms=<y> n500_median_ms=<z>
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

from channel import OUTDOOR, WlanModel

FIELD_M = 200.0
STEP_S = 0.25


def measure(n: int, interference: bool, steps: int, seed: int = 1,
            in_reach: bool = False) -> tuple[float, float]:
    """Median (wall, CPU) milliseconds of ``steps`` model steps after a short warm-up (the
    full computation, or with ``in_reach`` the master's: ``WlanModel.step_in_reach``)."""
    rng = np.random.default_rng(seed)
    model = WlanModel([OUTDOOR.radio] * n, OUTDOOR.environment, OUTDOOR.packet_size,
                      interference=interference)
    pos = rng.uniform(0.0, FIELD_M, (n, 2))
    vel = rng.normal(0.0, 1.0, (n, 2))
    wall, cpu = [], []
    for i in range(steps + 3):
        pos = np.clip(pos + vel * STEP_S, 0.0, FIELD_M)
        w0, c0 = time.perf_counter(), time.thread_time()
        (model.step_in_reach if in_reach else model.step)(pos, vel, rng)
        if i >= 3:
            wall.append(time.perf_counter() - w0)
            cpu.append(time.thread_time() - c0)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def main() -> int:
    plain = measure(110, interference=False, steps=60)
    busy = measure(110, interference=True, steps=60)
    big = measure(500, interference=True, steps=15)
    big_plain = measure(500, interference=False, steps=15)
    big_reach = measure(500, interference=True, steps=15, in_reach=True)
    for label, (wall, cpu) in (("n=110", plain), ("n=110 interference", busy),
                               ("n=500 interference", big), ("n=500", big_plain),
                               ("n=500 interference, pairs in reach only", big_reach)):
        print(f"# {label}: median wall {wall:.2f} ms, median CPU {cpu:.2f} ms")
    print(f"channel: n=110 pairs={110 * 109} median_ms={plain[0]:.2f} "
          f"interference_median_ms={busy[0]:.2f} n500_median_ms={big[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
