"""Benchmark: reprogramming 110 senders × 109 peers, against forking ``tc -batch`` per netns.

    sudo .venv/bin/python tests/bench/bench_shaper.py [--nodes 110] [--backend auto] [--reps 5]

Targets stand in for robot containers: 110 network namespaces on one bridge (``NetnsLab``),
each attached with its 109 peers. The cost of shaping is the same as in a container's netns
(the master enters ``/proc/<pid>/ns/net`` exactly like ``/run/netns/<name>``).

Measured, each the median of ``--reps`` rounds:
* full: every one of the 11,990 pairs changes (delay, jitter, loss and rate);
* step: a random 10 % of pairs change (all four fields);
* baseline: ``nsenter --net=<ns> tc -batch FILE`` forked once per namespace for the full
  reprogram's kernel changes (the HTB classes; with the netem backend also the netem leaves).
  Under the nfqueue backend the delay/jitter/loss part has no tc equivalent, so the baseline
  covers less work than the shaper does.
"full" and "step" use ``apply_matrix`` (the master's path: the ΔQ model's n×n arrays) and
include ``flush()``, the time until every change is in effect; the mapping API (``apply`` with
DeltaQ rows) is timed once for comparison.

The run is bounded (``--budget-s``, SIGALRM) and removes every namespace it made, also on
failure or Ctrl-C. Last line:
``shaper: backend=<name> full_ms=<x> step_ms=<y> baseline_full_ms=<z> speedup=<z/x>``.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Mapping
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "support"))
from netnslab import NetnsLab

from channel.deltaq import DeltaQ, DeltaQMatrix
from channel.shaper import BACKENDS, choose_backend
from channel.shaper.base import KernelShaper
from channel.shaper.rules import tc_htb_batch, tc_netem_batch
from channel.shaper.spec import shaping_spec

Quality = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # loss, delay, jitter, rate


def random_quality(n: int, rng: np.random.Generator) -> Quality:
    """n×n ΔQ arrays [sender, receiver] like the ΔQ model's (the diagonal is never read)."""
    return (
        rng.uniform(0, 0.3, (n, n)),
        rng.uniform(1, 50, (n, n)),
        rng.uniform(0, 5, (n, n)),
        rng.uniform(1e6, 54e6, (n, n)),
    )


def perturbed(quality: Quality, fraction: float, rng: np.random.Generator, salt: int) -> Quality:
    """A copy in which ``fraction`` of the pairs change every field by more than a quantum."""
    loss, delay, jitter, rate = quality
    mask = np.ones(loss.shape, dtype=bool) if fraction >= 1 else rng.random(loss.shape) < fraction
    return (
        np.where(mask, np.minimum(0.9, loss + 0.01 * (1 + salt % 2)), loss),
        np.where(mask, delay + 0.5 + salt % 5, delay),
        np.where(mask, jitter + 0.3, jitter),
        np.where(mask, rate * (1.0 + 0.05 * (1 + salt % 3)), rate),
    )


def rows_of(names: list[str], quality: Quality) -> dict[str, dict[str, DeltaQ]]:
    """The same step as DeltaQ rows (the mapping API)."""
    loss, delay, jitter, rate = (a.tolist() for a in quality)
    return {
        me: {
            p: DeltaQ(loss[i][j], delay[i][j], jitter[i][j], rate[i][j])
            for j, p in enumerate(names)
            if j != i
        }
        for i, me in enumerate(names)
    }


def timed_apply(shaper: KernelShaper, names: list[str], quality: Quality) -> tuple[float, int]:
    """The master's fast path: one apply_matrix per step, then flush (all in effect)."""
    start = time.perf_counter()
    n = len(names)
    pairs = shaper.apply_matrix(DeltaQMatrix(tuple(names), *quality, np.ones((n, n), bool)))
    shaper.flush(timeout_s=30)
    return (time.perf_counter() - start) * 1e3, pairs


def timed_rows(shaper: KernelShaper, rows: dict[str, dict[str, DeltaQ]]) -> tuple[float, int]:
    """The mapping path: apply(node, row) per sender, then flush."""
    start = time.perf_counter()
    pairs = sum(shaper.apply(me, row) for me, row in rows.items())
    shaper.flush(timeout_s=30)
    return (time.perf_counter() - start) * 1e3, pairs


def baseline_ms(shaper: KernelShaper, lab: NetnsLab, quality: Quality) -> float:
    """Fork ``nsenter --net=… tc -batch FILE`` once per namespace for the same changes."""
    files = {}
    tmp = tempfile.mkdtemp(prefix="bench-shaper-")
    rows = rows_of([n.name for n in lab.nodes], quality)
    for node in lab.nodes:
        att = shaper._node(node.name)
        spec = shaping_spec(rows[node.name], att.layout)
        text = tc_htb_batch(node.ifname, att.layout, spec, "change")
        if shaper.name == "netem":
            text += tc_netem_batch(node.ifname, att.layout, spec, "change")
        path = os.path.join(tmp, f"{node.name}.tc")
        with open(path, "w") as f:
            f.write(text)
        files[node.netns_path] = path
    start = time.perf_counter()
    for netns, path in files.items():
        subprocess.run(["nsenter", f"--net={netns}", "tc", "-batch", path], check=True)
    elapsed = (time.perf_counter() - start) * 1e3
    for path in files.values():
        os.unlink(path)
    os.rmdir(tmp)
    return elapsed


_RATE = re.compile(r"class htb 1:([0-9a-f]+) .*? rate (\d+(?:\.\d+)?)(bit|Kbit|Mbit|Gbit)")
_UNIT = {"bit": 1, "Kbit": 1e3, "Mbit": 1e6, "Gbit": 1e9}


def verify_sample(shaper: KernelShaper, lab: NetnsLab, rng: np.random.Generator) -> int:
    """Read a few senders' HTB classes back with ``tc`` (untimed): the kernel really changed."""
    checked = 0
    for node in rng.choice(lab.nodes, size=min(3, len(lab.nodes)), replace=False):
        att = shaper._node(node.name)
        text = subprocess.run(
            ["ip", "netns", "exec", node.netns, "tc", "class", "show", "dev", node.ifname],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
        for minor, value, unit in _RATE.findall(text):
            want = att.htb_rate[int(minor, 16) - 1]
            got = float(value) * _UNIT[unit]
            if abs(got - want) > 0.01 * want:
                raise AssertionError(f"{node.name} class 1:{minor}: kernel {got}, shaper {want}")
            checked += 1
    return checked


def attach_all(shaper: KernelShaper, lab: NetnsLab) -> float:
    start = time.perf_counter()
    for me in lab.nodes:
        peers: Mapping[str, str] = {o.name: o.ip for o in lab.nodes if o is not me}
        shaper.attach(me.name, me.ns, me.ifname, peers)
    return (time.perf_counter() - start) * 1e3


def run(args: argparse.Namespace) -> str:
    rng = np.random.default_rng(args.seed)
    backend = choose_backend(args.backend)
    with NetnsLab(f"bs{uuid.uuid4().hex[:4]}", args.nodes) as lab:
        shaper = BACKENDS.create(backend)
        assert isinstance(shaper, KernelShaper)
        try:
            return measure(shaper, lab, rng, args)
        finally:
            start = time.perf_counter()
            shaper.close()
            print(f"teardown of {args.nodes} senders: {(time.perf_counter() - start):.1f} s")


def measure(
    shaper: KernelShaper, lab: NetnsLab, rng: np.random.Generator, args: argparse.Namespace
) -> str:
    names = [n.name for n in lab.nodes]
    pairs = len(names) * (len(names) - 1)
    print(f"targets: {len(names)} network namespaces on a bridge (not containers), {pairs} pairs")
    attach_s = attach_all(shaper, lab) / 1e3
    print(f"attach (nft table, HTB root, {len(names) - 1} classes each): {attach_s:.1f} s")
    quality = random_quality(len(names), rng)
    first_ms, changed = timed_apply(shaper, names, quality)
    print(f"first apply (all pairs from CUT): {first_ms:.1f} ms, {changed} pairs")
    full, step = [], []
    for rep in range(args.reps):
        quality = perturbed(quality, 1.0, rng, rep)
        ms, changed = timed_apply(shaper, names, quality)
        assert changed == pairs, f"full reprogram changed {changed} of {pairs} pairs"
        full.append(ms)
        quality = perturbed(quality, 0.10, rng, rep + 7)
        ms, changed = timed_apply(shaper, names, quality)
        step.append(ms)
        print(f"round {rep}: full {full[-1]:.1f} ms ({pairs} pairs), step {ms:.1f} ms ({changed})")
    print(f"read back {verify_sample(shaper, lab, rng)} HTB classes with tc: all match")
    quality = perturbed(quality, 1.0, rng, 11)
    rows_ms, changed = timed_rows(shaper, rows_of(names, quality))
    print(f"mapping API (apply per sender, DeltaQ rows), full: {rows_ms:.1f} ms ({changed} pairs)")
    base = [baseline_ms(shaper, lab, quality) for _ in range(args.baseline_reps)]
    full_ms, step_ms = statistics.median(full), statistics.median(step)
    base_ms = statistics.median(base) if base else float("nan")
    print(f"baseline rounds (ms): {', '.join(f'{b:.0f}' for b in base)}")
    return (
        f"shaper: backend={shaper.name} full_ms={full_ms:.1f} step_ms={step_ms:.1f} "
        f"baseline_full_ms={base_ms:.1f} speedup={base_ms / full_ms:.1f}"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=110)
    parser.add_argument("--backend", default="auto")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--baseline-reps", type=int, default=3, help="0: skip the baseline")
    parser.add_argument("--budget-s", type=int, default=600)
    args = parser.parse_args()
    if os.geteuid() != 0:
        print("bench_shaper needs root (network namespaces)", file=sys.stderr)
        return 2

    def out_of_time(signum: int, frame: object) -> None:
        raise TimeoutError(f"benchmark exceeded its budget of {args.budget_s} s")

    signal.signal(signal.SIGALRM, out_of_time)
    signal.signal(signal.SIGTERM, out_of_time)
    signal.alarm(args.budget_s)
    try:
        line = run(args)
    finally:
        signal.alarm(0)
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
