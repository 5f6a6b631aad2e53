"""Benchmark of the Map Manager's own work per step with scenario 5 (100 robots, 40 obstacles).

Everything the Map Manager does in a step except waiting for the robots: obstacle sensing,
neighbourhood from the master's connected pairs, one hardware frame per robot (built and encoded,
written to a null server), decoding the robots' reports (every robot re-plans every
``--replan-every`` steps, sending a 6-waypoint trajectory; the others send "unchanged"), moving
the world with swept collision checks, and building the WorldReport. Robots drive straight to
their destinations; "connected" is every pair within 100 m (the outdoor preset's range). The
robot side's cost is the planner's (tests/bench/bench_planner.py); its messaging is tiny.

    .venv/bin/python tests/bench/bench_spaces.py [--steps 400]

The last line is machine-readable:

    spaces: robots=100 obstacles=40 median_ms=<x> p99_ms=<y> cpu_median_ms=<z>
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from mapmanager.space import MapManagerSpace
from rune_master.definitions import load_scenario
from runespace.messages import RobotManagementMessage, decode, encode, to_map_manager
from runespace.protocol import Release, SpaceAddress, SpaceConfig
from runespace.scenario import Scenario

REPO = Path(__file__).resolve().parents[2]
STEP_S = 0.25
RANGE_M = 100.0


class NullLog:
    """Keeps only the step lines' cost breakdown."""

    def __init__(self) -> None:
        self.ms: list[dict] = []

    def write(self, event: str, **fields) -> None:
        if event == "step":
            self.ms.append(fields["ms"])

    def flush(self) -> None:
        pass


class NullServer:
    """Frames go nowhere (their bytes are counted); reports are decoded from encoded lines."""

    def __init__(self) -> None:
        self.lines: list[bytes] = []
        self.sent_bytes = 0

    def send(self, robot: str, line: bytes) -> bool:
        self.sent_bytes += len(line) + 1
        return True

    def collect(self, step: int, timeout_s: float):
        reports = [decode(to_map_manager, line)[0] for line in self.lines]
        return reports, []


class Experiment:
    def __init__(self, scenario: Scenario) -> None:
        directory = [SpaceAddress(name="map_manager", kind="map_manager",
                                  management_ip="10.0.0.1")]
        directory += [SpaceAddress(name=r.id, kind="robot", management_ip=f"10.0.1.{i % 250}",
                                   experiment_ip=f"10.1.{i // 250}.{i % 250 + 2}")
                      for i, r in enumerate(scenario.robots)]
        config = SpaceConfig(experiment="bench", space="map_manager", kind="map_manager",
                             step_s=STEP_S, directory=directory, scenario=scenario.to_json())
        self.server = NullServer()
        self.log = NullLog()
        self.space = MapManagerSpace(config, scenario, self.server,  # type: ignore[arg-type]
                                     self.log)  # type: ignore[arg-type]
        self.robots = scenario.robots

    def reports(self, k: int, replan_every: int) -> list[bytes]:
        """Each robot's report line of step k: a fresh straight trajectory now and then."""
        lines = []
        w = self.space.world
        for i, r in enumerate(self.robots):
            traj = None
            if (k + i) % replan_every == 0 or k == 0:
                p, d = w.position[i], np.asarray(r.destination, float)
                ts = k * STEP_S + np.linspace(0, np.linalg.norm(d - p) / r.max_velocity, 6)
                pts = p + (d - p) * np.linspace(0, 1, 6)[:, None]
                traj = np.column_stack([ts, pts]).tolist()
            lines.append(encode(RobotManagementMessage(id=r.id, step=k, trajectory=traj)))
        return lines

    def connected(self) -> list[tuple[str, str]]:
        w = self.space.world
        d = np.linalg.norm(w.position[:, None] - w.position[None], axis=2)
        here = w.present
        ok = (d < RANGE_M) & here[:, None] & here[None, :]
        np.fill_diagonal(ok, False)
        return [(w.ids[a], w.ids[b]) for a, b in zip(*np.nonzero(ok), strict=True)]


def measure(steps: int, replan_every: int) -> tuple[list[float], list[float], Experiment]:
    scenario = load_scenario(REPO / "scenarios/scenario5/scenario.yaml")
    exp = Experiment(scenario)
    wall, cpu = [], []
    for k in range(steps):
        exp.server.lines = exp.reports(k, replan_every)  # the robots' side: not timed
        release = Release(step=k, t=k * STEP_S, step_s=STEP_S, connected=exp.connected())
        w0, c0 = time.perf_counter(), time.thread_time()
        exp.space.step(release)
        wall.append((time.perf_counter() - w0) * 1000)
        cpu.append((time.thread_time() - c0) * 1000)
    return wall, cpu, exp


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--replan-every", type=int, default=20)
    args = parser.parse_args()
    wall, cpu, exp = measure(args.steps, args.replan_every)
    w = exp.space.world
    q = statistics.quantiles(wall, n=100)
    print(f"steps={args.steps} robots={len(w.ids)} obstacles={len(w.obstacles.ids)} "
          f"frames_bytes_per_step={exp.server.sent_bytes / args.steps:.0f} "
          f"collisions={w.collisions} arrived={int(w.arrived.sum())}")
    parts = {k: statistics.median(m[k] for m in exp.log.ms) for k in exp.log.ms[0]}
    print("median ms by part: " + " ".join(f"{k}={v:.2f}" for k, v in parts.items()))
    print(f"spaces: robots={len(w.ids)} obstacles={len(w.obstacles.ids)} "
          f"median_ms={statistics.median(wall):.2f} p99_ms={q[98]:.2f} "
          f"cpu_median_ms={statistics.median(cpu):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
