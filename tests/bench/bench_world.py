"""Benchmark of the Map Manager's ground truth per step: collision check and visual sensor.

Two scenarios: scenario 5 (100 robots, 40 disc obstacles on 200 m) and the office (10 robots, 27
boxes and 2 polygons: walls, desks, a counter, a pillar). Each step the world senses obstacles
(``World.sense_obstacles``) and checks collisions over the step's motion (``World._collisions``,
FCL's broad phase over every body's swept volume, then the narrow phase); both are timed alone,
in wall and CPU time, and the FCL queries of the step are counted (broad-phase manager queries
and narrow-phase calls). In scenario 5 robots drive straight to their destinations; in the
office they follow the trajectories ``rune plan`` finds (through the doorways). Robots leave
the field on arrival, so later steps have fewer bodies: medians are over the steps with at
least half the robots present.

    .venv/bin/python tests/bench/bench_world.py [--steps 400] [--fcl-circles]

The last lines are machine-readable, one per scenario:

    world: scenario=<s> collide_ms=<x> sense_ms=<y> fcl_queries=<n>
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from mapmanager.world import World
from robot.offline import plan_scenario
from rune_master.definitions import load_scenario

REPO = Path(__file__).resolve().parents[2]
STEP_S = 0.25


def _straight(world: World) -> None:
    for i in range(len(world.ids)):
        p, d = world.position[i], world.destination[i]
        duration = float(np.linalg.norm(d - p) / world.vmax[i])
        world.set_trajectory(i, np.array([[0.0, *p], [duration, *d]]))


def _planned(world: World, scenario) -> None:
    """The trajectories of the offline prioritized planner (`rune plan`), with full knowledge."""
    for plan in plan_scenario(scenario, expansions=400):  # the same paths on every machine
        if plan.trajectory is not None:
            world.set_trajectory(world.index[plan.id], plan.trajectory.waypoints)


def measure(name: str, steps: int, fcl_circles: bool) -> dict[str, float]:
    scenario = load_scenario(REPO / "scenarios" / name / "scenario.yaml")
    world = World.from_scenario(scenario, exact_circles=not fcl_circles)
    if any(o.shape.kind != "circle" for o in scenario.obstacles):
        _planned(world, scenario)
    else:
        _straight(world)
    timed: dict[str, list[float]] = {"collide": [], "collide_cpu": [], "sense": [],
                                     "sense_cpu": [], "queries": [], "present": []}
    collide = world._collisions

    def timed_collisions(*args, **kwargs):
        w0, c0 = time.perf_counter(), time.thread_time()
        out = collide(*args, **kwargs)
        timed["collide"].append((time.perf_counter() - w0) * 1000)
        timed["collide_cpu"].append((time.thread_time() - c0) * 1000)
        return out

    world._collisions = timed_collisions  # type: ignore[method-assign]
    for k in range(steps):
        t = k * STEP_S
        timed["present"].append(float(world.present.sum()))
        w0, c0 = time.perf_counter(), time.thread_time()
        world.sense_obstacles(t)
        timed["sense"].append((time.perf_counter() - w0) * 1000)
        timed["sense_cpu"].append((time.thread_time() - c0) * 1000)
        sense_queries = world.fcl_queries["sense"]
        world.advance(t, t + STEP_S)
        timed["queries"].append(sense_queries + world.fcl_queries["collide"])
        if world.arrived.all():
            break
    busy = [i for i, n in enumerate(timed["present"]) if n >= len(world.ids) / 2]
    out = {key: statistics.median(values[i] for i in busy) for key, values in timed.items()}
    out.update(steps=len(timed["sense"]), busy_steps=len(busy), robots=len(world.ids),
               obstacles=len(world.obstacles.ids), shapes=len(world.obstacles.bodies),
               collisions=world.collisions, arrived=int(world.arrived.sum()),
               queries_max=max(timed["queries"]))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--fcl-circles", action="store_true",
                        help="discs through FCL too, not the closed form")
    args = parser.parse_args()
    results = {name: measure(name, args.steps if name != "office" else 4 * args.steps,
                             args.fcl_circles)
               for name in ("scenario5", "office")}
    for name, r in results.items():
        print(f"{name}: robots={r['robots']} obstacles={r['obstacles']} shapes={r['shapes']} "
              f"steps={r['steps']} (median over {r['busy_steps']} with half the robots or more) "
              f"collisions={r['collisions']} arrived={r['arrived']} "
              f"collide_cpu_ms={r['collide_cpu']:.3f} sense_cpu_ms={r['sense_cpu']:.3f} "
              f"fcl_queries_max={r['queries_max']}")
    for name, r in results.items():
        print(f"world: scenario={name} collide_ms={r['collide']:.3f} sense_ms={r['sense']:.3f} "
              f"fcl_queries={r['queries']:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
