"""The netem VM harness gives a real netem kernel: packets across a shaped veth show the ΔQ.

Why: the machines' own kernel has no sch_netem, so the netem shaper's fidelity tests run in the
QEMU VM of ``tests/vm``. This test proves that harness: inside the VM two network namespaces
are joined by a veth, HTB + u32 send one destination through a netem leaf (delay 20 ms, loss
10 %) and another through a rate-limited default class; ICMP pings and a UDP stream measure
what crossed (``tests/vm/guest_netem_probe.py``).

Tolerances, from measurements on this project's 2-core machines (see tests/vm/README.md):

* ``icount`` clock (virtual, advanced per instruction, idle skipped): 200 pings gave RTTs of
  20.05–20.24 ms, whatever the host's load. netem never delivers early, so every RTT must be
  ≥ the delay; the guest's own processing adds ~0.05 ms, so the median must be within
  1 % + 0.5 ms above it and the 95th percentile within 5 % + 1 ms.
* ``realtime`` clock (the host's): the emulator's scheduling adds delay, never removes it, and
  grows with the host's load (median 22 ms on a quiet host, 30 ms at load 5, p95 up to 300 ms).
  Only the lower bound is strict; the upper bound just shows the delay is netem's.
* Rate: HTB class of 8 Mbit/s on the default class, UDP offered at twice that. icount gave
  7.68 Mbit/s of payload, exactly 8 Mbit/s · 1000/1042 (HTB counts Ethernet frames), so ±3 %;
  realtime gave 6.4 (the emulated sender falls short), so there only "never above the rate".
* Loss is netem's independent per-packet drop, so the count of lost probes is binomial(n, p);
  it must fall inside the central interval of probability 1 − 1e-4.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "vm"))
import netemvm

PROBE = Path(__file__).resolve().parents[1] / "vm" / "guest_netem_probe.py"
DELAY_MS, LOSS = 20.0, 0.10
RATE_KBIT = 8000.0
#: HTB counts whole Ethernet frames: 14 (Ethernet) + 20 (IPv4) + 8 (UDP) bytes per datagram.
EXPECTED_GOODPUT_BPS = RATE_KBIT * 1000 * 1000 / (1000 + 42)
ALPHA = 1e-4

pytestmark = [pytest.mark.root, pytest.mark.slow]


def binomial_interval(n: int, p: float, alpha: float) -> tuple[int, int]:
    """Smallest lo and largest hi with P(X < lo) ≤ alpha/2 and P(X > hi) ≤ alpha/2."""
    pmf = [math.comb(n, k) * p**k * (1 - p) ** (n - k) for k in range(n + 1)]
    lo, tail = 0, 0.0
    while tail + pmf[lo] <= alpha / 2:
        tail += pmf[lo]
        lo += 1
    hi, tail = n, 0.0
    while tail + pmf[hi] <= alpha / 2:
        tail += pmf[hi]
        hi -= 1
    return lo, hi


def test_binomial_interval_covers_mean_and_narrows_with_alpha() -> None:
    lo, hi = binomial_interval(200, 0.1, 1e-4)
    assert lo < 20 < hi
    lo2, hi2 = binomial_interval(200, 0.1, 0.05)
    assert lo <= lo2 < hi2 <= hi
    assert binomial_interval(10, 0.0, 1e-4) == (0, 0)


def run_probe(clock: netemvm.Clock, count: int) -> dict:
    result = netemvm.run_in_vm(str(PROBE), timeout_s=300,
                               args=[str(DELAY_MS), str(LOSS * 100), str(count), "10",
                                     str(RATE_KBIT)],
                               clock=clock)
    assert result.returncode == 0, f"probe failed:\n{result.stderr}\n{result.console[-2000:]}"
    report = json.loads(result.stdout)
    assert report["kernel"] == netemvm.VmAssets.load().version  # the VM's kernel, not ours
    assert "netem" in report["qdisc"] and "delay 20ms" in report["qdisc"]
    assert "loss 10%" in report["qdisc"]
    return report


def check_loss(report: dict) -> None:
    lo, hi = binomial_interval(report["sent"], LOSS, ALPHA)
    assert lo <= report["lost"] <= hi, f"{report['lost']} of {report['sent']} lost"
    assert len(report["unshaped_rtt_ms"]) == report["unshaped_sent"]  # default class: no loss


def test_netem_delay_and_loss_exact_on_virtual_clock(netem_vm) -> None:
    report = run_probe("icount", count=200)
    rtt = sorted(report["rtt_ms"])
    p95 = statistics.quantiles(rtt, n=20)[-1]
    assert rtt[0] >= DELAY_MS
    assert statistics.median(rtt) <= DELAY_MS * 1.01 + 0.5
    assert p95 <= DELAY_MS * 1.05 + 1.0
    assert statistics.median(report["unshaped_rtt_ms"]) < 1.0
    check_loss(report)
    assert report["udp_goodput_bps"] == pytest.approx(EXPECTED_GOODPUT_BPS, rel=0.03)


def test_netem_delay_holds_on_host_clock(netem_vm) -> None:
    report = run_probe("realtime", count=100)
    rtt = sorted(report["rtt_ms"])
    assert rtt[0] >= DELAY_MS
    assert statistics.median(rtt) < DELAY_MS + 50.0
    assert statistics.median(report["unshaped_rtt_ms"]) < statistics.median(rtt) - DELAY_MS / 2
    check_loss(report)
    # A slow, loaded emulator may not even offer the rate; HTB must still never exceed it.
    assert 0 < report["udp_goodput_bps"] <= EXPECTED_GOODPUT_BPS * 1.03
