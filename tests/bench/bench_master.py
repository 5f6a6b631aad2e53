"""The master's step and the Map Manager's at 1,000 and 2,000 robots, no containers.

Scenario 5's density (2.5 robots and one obstacle per 1,000 m², outdoor preset, 250 ms steps):
the field is a square of √(n/0.0025) m, placed from a seed as scenario 5 is. The robots drive
straight to their destinations in the Map Manager's own world (``mapmanager.world.World``);
each step then runs what the master does between gathering barrier k and releasing it:

* ΔQ: :meth:`DeltaQTable.step` (QOMET over the pairs in reach, then the CONDUIT, override,
  fault and out-of-the-run layers: one user override, one link fault, and a partition that
  cuts a tenth of the robots from the rest, n²/5 pairs, are set);
* shaper plan: the quantised changes of the step (:class:`channel.shaper.changes.LinkChanges`,
  quantisation and change detection over the links);
* release: the connected pairs for the Map Manager and :meth:`StepBarrier.release` to every
  space (fake spaces: a callback each, as the space endpoint's replies are);
* the live view's frame (:meth:`LiveView.observe`, no page subscribed);

and then the Map Manager's own step at the released t_k (``MapManagerSpace.step``, its log
written to a temporary file): the visual sensor (obstacles and stopped robots), the
neighbourhood news from the connected pairs, every robot's frame encoded and handed to a fake
management server (robots that report nothing; their straight trajectories are set in its
world), the motion and collision check, and its report to the master.

Times are wall-clock per step (p95 over the measured steps, after two warm-up steps, the first
of which starts every pair's ARF); CPU per step goes on the comment lines, as other processes on
a shared machine inflate wall-clock figures. One process, one thread (numpy does not thread
these operations). The last lines are machine-readable:

    master: robots=1000 deltaq_ms_p95=<x> step_ms_p95=<y> pairs_computed=<p> map_manager_ms_p95=<z>

``pairs_computed`` is the median number of pairs in reach a step (those the model runs FER,
ARF and the MAC ΔQ for); ``--full`` also times the full computation over every pair (a model
and a stream of its own, in step) and the shaper's whole-matrix quantisation
(``quantise_step``) over the first steps, and checks that their quantised ΔQ is the table's on
every pair the override and the faults leave alone.

With ``--scale500`` (``make bench-master`` gives it), then the whole testbed at 500 robots on
this host: ``rune run scenarios/scenario7-500`` (scenario 5's density, fast mode: real
containers, real shaping), read from its ``summary.json``:

    master: scale500 fast steps_per_s=<s> bringup_s=<b> mem_mib_per_robot=<m> arrived=<a>/<n>
            collisions=<c> master_cpu_ms_per_step=<x> teardown_s=<t> results=<folder>

``steps_per_s`` is the steps over the stepping's wall time; ``bringup_s`` the start to every
container running with its namespaces prepared; ``mem_mib_per_robot`` the robot containers'
own cgroup memory (summary ``usage``).

    .venv/bin/python tests/bench/bench_master.py [--robots 1000 2000] [--steps 30] [--full]
                                                 [--scale500 [--results DIR]]
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from channel import connected as connected_of
from channel.deltaq import DeltaQ
from channel.shaper.base import quantise_step
from channel.shaper.batch import quantise_arrays
from channel.shaper.changes import LinkChanges
from mapmanager.space import MapManagerSpace
from rune_master.definitions import load_scenario
from rune_master.definitions.random_layout import place_random
from rune_master.definitions.scenario_schema import RandomModel
from rune_master.step.barrier import StepBarrier
from rune_master.step.deltaq import DeltaQTable, wlan_model
from rune_master.view.live import LiveView
from runespace.logs import JsonlLog
from runespace.protocol import Release, SpaceConfig

ROOT = Path(__file__).resolve().parents[2]
SCALE500 = "scenario7-500"  # --scale500: 500 robots, scenario 5's density, fast mode
DENSITY_ROBOTS = 100 / 200.0**2  # scenario 5: per m²
FULL_STEPS = 6  # with --full, the first steps are computed over every pair too, and compared
DENSITY_OBSTACLES = 40 / 200.0**2

SCENARIO = """\
name: bench-master-{n}
description: {n} robots at scenario 5's density
environment:
  preset: outdoor
robot_defaults:
  radius: 1.0
  max_velocity: 0.5
sensors:
  visual_range: 10.0
step_ms: 250
time_limit_s: 1500
mode: fast
on_arrival: leave
"""


def scenario_of(n: int):
    """The scenario file's settings with scenario 5's random placement for ``n`` robots,
    placed here: an experiment has at most 1,024 spaces, and this goes beyond."""
    side = math.sqrt(n / DENSITY_ROBOTS)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scenario.yaml"
        path.write_text(SCENARIO.format(n=n) + "robots:\n  - {id: rb0, priority: 1, "
                        "source: [0, 0], destination: [1, 1]}\n")
        base = load_scenario(path)
    spec = RandomModel.model_construct(robots=n, obstacles=round(DENSITY_OBSTACLES * side**2),
                                       range=side, obstacle_radius=(1.0, 2.0), seed=5,
                                       margin=0.5, min_travel=60.0)
    robots, obstacles = place_random(spec, np.random.default_rng(spec.seed), robot_radius=1.0,
                                     max_velocity=0.5)
    return dataclasses.replace(base, robots=robots, obstacles=obstacles), side


def p95(values: list[float]) -> float:
    return float(np.percentile(values, 95))


class Clocks:
    """Wall and CPU milliseconds of named parts, per step."""

    def __init__(self) -> None:
        self.wall: dict[str, list[float]] = {}
        self.cpu: dict[str, list[float]] = {}

    def time(self, name: str, fn, *args):
        w0, c0 = time.perf_counter(), time.thread_time()
        out = fn(*args)
        self.wall.setdefault(name, []).append((time.perf_counter() - w0) * 1e3)
        self.cpu.setdefault(name, []).append((time.thread_time() - c0) * 1e3)
        return out


class FakeRobots:
    """The Map Manager's management server with robots that take their frames and report
    nothing (their trajectories are set in the world): what its step costs without them."""

    def __init__(self) -> None:
        self.frames = 0

    def send(self, robot: str, line: bytes) -> bool:
        self.frames += 1
        return True

    def collect(self, step: int, timeout_s: float) -> tuple[list, list[str]]:
        return [], []

    def forget(self, robot: str) -> None:
        pass

    def take_faulty(self) -> dict[str, str]:
        return {}  # no robot breaks the protocol here


def measure(n: int, steps: int, full: bool) -> dict[str, float]:
    scenario, side = scenario_of(n)
    robots = list(scenario.robot_ids)
    view = LiveView(scenario)
    config = SpaceConfig(experiment="bench", space="map_manager", kind="map_manager",
                         step_s=scenario.step_ms / 1000.0, directory=[], scenario={})
    fake = FakeRobots()
    logs = tempfile.TemporaryDirectory()
    map_manager = MapManagerSpace(config, scenario, fake,  # type: ignore[arg-type]
                                  JsonlLog(Path(logs.name) / "map_manager.jsonl"))
    world = map_manager.world
    for i in range(len(world.ids)):
        p, d = world.position[i], world.destination[i]
        duration = float(np.linalg.norm(d - p) / world.vmax[i])
        world.set_trajectory(i, np.array([[0.0, *p], [duration, *d]]))
    everyone = {r: robots for r in robots}
    table = DeltaQTable(wlan_model(scenario, robots), robots, everyone,
                        np.random.default_rng(scenario.seed))
    table.set_override(robots[0], robots[1], DeltaQ(0.05, 10.0, 1.0, 1e6))
    table.set_fault("bench-link", {(robots[2], robots[3]): {"loss": 0.2}})
    # a partition: a tenth of the robots cut from the rest (n²/5 pairs held by one fault)
    cut, rest = robots[: n // 10], robots[n // 10:]
    table.set_fault("bench-partition", {pair: {"loss": 1.0, "bandwidth_bps": 0.0}
                                        for a in cut for b in rest
                                        for pair in ((a, b), (b, a))})
    changes = LinkChanges()
    spaces = ["map_manager", *robots]
    barrier = StepBarrier(spaces)
    released = [0]

    def reply(frame) -> None:
        released[0] += 1

    clocks, in_reach, linked = Clocks(), [], []
    step_s = scenario.step_ms / 1000.0
    report = map_manager.report()
    # the full computation, on a model and a stream of its own, in step with the table's
    full_model, full_rng = wlan_model(scenario, robots), np.random.default_rng(scenario.seed)
    for k in range(steps + 2):
        t = k * step_s
        for s in spaces:
            barrier.arrive_nowait(s, k, None, reply)
        w0, c0 = time.perf_counter(), time.thread_time()
        matrix = clocks.time("deltaq", table.step, report.positions, report.velocities, ())
        clocks.time("shaper", changes.step, matrix)
        connected = clocks.time("connected", matrix.connected_pairs)
        release = Release(step=k, t=t, step_s=step_s, connected=connected, out=[])
        clocks.time("release", barrier.release, k, t, step_s, {"map_manager": release})
        clocks.time("view", view.observe, k, t, report, matrix, ())
        clocks.wall.setdefault("step", []).append((time.perf_counter() - w0) * 1e3)
        clocks.cpu.setdefault("step", []).append((time.thread_time() - c0) * 1e3)
        if full and k < FULL_STEPS:
            q = clocks.time("full_model", full_model.step,
                            *_arrays(robots, report.positions, report.velocities), full_rng)
            q_full = quantise_arrays(q.loss, q.delay_ms, q.jitter_ms, q.bandwidth_bps,
                                     connected_of(q))
            q_step = clocks.time("full_quantise", quantise_step, matrix)
            # the override and the faults are the table's own layers: compare the rest
            held = np.zeros((n, n), dtype=bool)
            held[0, 1] = held[2, 3] = True
            held[: n // 10, n // 10:] = held[n // 10:, : n // 10] = True
            assert np.array_equal(q_step[~held], q_full[~held]), f"step {k}: ΔQ differs"
        report = clocks.time("map_manager", map_manager.step, release)
        assert table.quality is not None
        in_reach.append(table.quality.pairs.size)
        linked.append(len(connected))
    logs.cleanup()
    assert released[0] == (steps + 2) * len(spaces)
    assert fake.frames >= (steps + 2) * (n // 2)  # the Map Manager wrote the robots' frames
    out = {f"{name}_p95": p95(v[2:]) for name, v in clocks.wall.items()
           if not name.startswith("full")}
    out |= {f"{name}_cpu_p95": p95(v[2:]) for name, v in clocks.cpu.items()
            if not name.startswith("full")}
    out |= {f"{name}_median": float(np.median(v[1:])) for name, v in clocks.wall.items()
            if name.startswith("full")}
    out.update(side=side, pairs=float(np.median(in_reach)), linked=float(np.median(linked)),
               obstacles=len(world.obstacles.ids))
    return out


def _arrays(robots, positions, velocities):
    pos = np.array([positions.get(r, (1e9, 1e9)) for r in robots], dtype=float)
    vel = np.array([velocities.get(r, (0.0, 0.0)) for r in robots], dtype=float)
    return pos, vel


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[1000, 2000])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--full", action="store_true",
                        help="also time the full computation over every pair, for comparison")
    parser.add_argument("--scale500", action="store_true",
                        help="then run scenarios/scenario7-500 (500 robots, fast mode) here")
    parser.add_argument("--results", default=str(ROOT / "results" / "bench-master"),
                        help="where --scale500's run leaves its results folder")
    args = parser.parse_args()
    asyncio.set_event_loop(asyncio.new_event_loop())  # the barrier's event, as in the master
    results = {n: measure(n, args.steps, args.full) for n in args.robots}
    for n, r in results.items():
        print(f"# robots={n} field={r['side']:.0f} m obstacles={r['obstacles']} "
              f"pairs_in_reach={r['pairs']:.0f} of {n * (n - 1)} linked={r['linked']:.0f}")
        parts = ("deltaq", "shaper", "connected", "release", "view", "step", "map_manager")
        print("#   wall p95 ms: " + " ".join(f"{p}={r[p + '_p95']:.2f}" for p in parts))
        print("#   cpu p95 ms:  " + " ".join(f"{p}={r[p + '_cpu_p95']:.2f}" for p in parts))
        if "full_model_median" in r:
            print(f"#   for comparison, median ms: full model over every pair "
                  f"{r['full_model_median']:.1f}, whole-matrix quantise_step "
                  f"{r['full_quantise_median']:.1f}")
    for n, r in results.items():
        print(f"master: robots={n} deltaq_ms_p95={r['deltaq_p95']:.1f} "
              f"step_ms_p95={r['step_p95']:.1f} pairs_computed={r['pairs']:.0f} "
              f"map_manager_ms_p95={r['map_manager_p95']:.1f}")
    if args.scale500:
        run = scale500(Path(args.results))
        print(scale500_line(run), flush=True)
        return 0 if "failed" not in run else 1
    return 0


def scale500(results: Path) -> dict:
    """``rune run scenarios/scenario7-500`` as a user runs it; its summary's figures."""
    results.mkdir(parents=True, exist_ok=True)
    before = set(results.glob(f"{SCALE500}-*"))
    cmd = [str(ROOT / ".venv" / "bin" / "rune"), "run", f"scenarios/{SCALE500}",
           "--results", str(results)]
    print(f"# {' '.join(cmd)}", flush=True)
    status = subprocess.run(cmd, cwd=ROOT).returncode
    found = sorted(set(results.glob(f"{SCALE500}-*")) - before)
    if not found or not (found[-1] / "summary.json").exists():
        return {"failed": f"exit {status}, no summary"}
    s = json.loads((found[-1] / "summary.json").read_text())
    usage = s.get("usage") or {}
    wall = s.get("wall_s") or 0.0
    return {"steps_per_s": round(s["steps"] / wall, 2) if wall else None,
            "bringup_s": s.get("bringup_s"), "mem_mib_per_robot": usage.get("mem_mib_per_robot"),
            "arrived": s["arrived"], "robot_count": s["robot_count"],
            "collisions": s["collisions"],
            "master_cpu_ms_per_step": s.get("master_cpu_ms_per_step"),
            "teardown_s": s.get("finish_s"), "exit": status, "results": str(found[-1])}


def scale500_line(r: dict) -> str:
    if "failed" in r:
        return f"master: scale500 fast failed ({r['failed']})"
    return (f"master: scale500 fast steps_per_s={r['steps_per_s']} bringup_s={r['bringup_s']} "
            f"mem_mib_per_robot={r['mem_mib_per_robot']} "
            f"arrived={r['arrived']}/{r['robot_count']} collisions={r['collisions']} "
            f"master_cpu_ms_per_step={r['master_cpu_ms_per_step']} "
            f"teardown_s={r['teardown_s']} results={r['results']}")


if __name__ == "__main__":
    sys.exit(main())
