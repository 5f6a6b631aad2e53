"""``rune plan FOLDER``: plan every robot of a scenario offline (no Docker), to check feasibility.

The master's CLI resolves the scenario file (so its errors name FILE:LINE:COL) and hands the
resolved scenario to this module as JSON on standard input, as it hands it to the spaces:
``python -m robot.offline [--expansions N] < scenario.json``; ``--problem FILE`` (``-``: stdin)
solves one planning problem instead (:mod:`robot.planner.problem`).

Prioritized planning as the robots do it (section 3.2.4), but with full knowledge: robots plan
in order of priority, highest first, each knowing every obstacle of the scenario (discs, boxes,
polygons; moving ones by their routes) and the trajectories of all higher-priority robots. It
answers "can every robot reach its goal, and how soon?" before a run; a real run knows less (the
visual sensor and the radio reveal the world step by step), so it can only take longer.

Each robot's budget is the scenario's planner ``t`` in CPU time, as the robots count it. A robot
that finds no path does what the robots do: it waits where it is for ``retry_steps`` steps and
plans again from there (the higher-priority robots have moved on meanwhile), up to ``attempts``
times in all. Prints one line per robot and a last, machine-readable line::

    plan: scenario=<name> robots=<n> found=<k> arrival_over_ideal_max=<x> plan_ms_max=<y>

Exit status 0 when every robot found a path, 1 otherwise (or when the scenario is invalid).
The planner is randomised and its budget is CPU time, so a robot that needs a long wait may be
found in one run and not the next; ``--expansions N`` budgets expansions instead, and the
result then depends on the scenario's seed alone.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from robot.planner import Disc, MovingDisc, PlannerParams, PlanningProblem, plan
from robot.planner.problem import run_plan_command
from runespace import shapes
from runespace.motion import ObstacleMotion
from runespace.scenario import Circle, Scenario
from runespace.trajectory import Trajectory


@dataclass(frozen=True)
class RobotPlan:
    id: str
    priority: int
    found: bool
    arrival_s: float | None
    ideal_s: float
    plan_ms: float
    attempts: int = 1
    reason: str = ""
    trajectory: Trajectory | None = None  # from t = 0, waiting at the source included


def _obstacles(scenario: Scenario) -> tuple[list[Disc], list[MovingDisc], list[shapes.Shape]]:
    discs, moving, bodies = [], [], []
    for ob in scenario.obstacles:
        if not isinstance(ob.shape, Circle):
            bodies.append(ob.geometry())
        elif ob.motion is None:
            discs.append(Disc(ob.position[0], ob.position[1], ob.shape.radius))
        else:
            route = ObstacleMotion.of(ob).trajectory_from(0.0, scenario.time_limit_s)
            moving.append(MovingDisc(ob.shape.radius, Trajectory(route)))
    return discs, moving, bodies


def plan_scenario(scenario: Scenario, attempts: int = 20, retry_steps: int = 4,
                  expansions: int | None = None, time_limit_s: float | None = None,
                  on_plan: Callable[[RobotPlan], None] = lambda plan: None) -> list[RobotPlan]:
    """Every robot's plan, highest priority first (see the module's docstring); ``on_plan``
    is told each as it is made.

    With ``expansions`` each attempt stops after that many expansions instead of after the CPU
    budget ``t``, so the result depends on the scenario's seed alone (not on the machine).
    Past ``time_limit_s`` (wall time, checked between attempts) no attempt starts: the robot
    being planned and those after it are reported as not planned.
    """
    deadline = None if time_limit_s is None else time.monotonic() + time_limit_s
    params = (PlannerParams.of(scenario.planner) if expansions is None
              else PlannerParams.of(scenario.planner, t=3600.0, max_expansions=expansions))
    discs, moving, bodies = _obstacles(scenario)
    leaves = scenario.on_arrival == "leave"
    hold = 0.0 if leaves else None
    out: list[RobotPlan] = []
    for rb in sorted(scenario.robots, key=lambda r: -r.priority):
        rng = np.random.default_rng([scenario.seed, zlib.crc32(rb.id.encode())])
        ideal = float(np.hypot(*np.subtract(rb.destination, rb.source))) / rb.max_velocity
        spent, tried = 0.0, 0
        result = None
        for attempt in range(1, attempts + 1):
            if deadline is not None and time.monotonic() > deadline:
                result = None  # out of time before this attempt: not planned
                break
            tried = attempt
            t0 = (attempt - 1) * retry_steps * scenario.step_s
            problem = PlanningProblem(source=rb.source, destination=rb.destination,
                                      radius=rb.radius, vmax=rb.max_velocity, t0=t0,
                                      static=tuple(discs), moving=tuple(moving),
                                      shapes=tuple(bodies), hold_after_arrival=hold,
                                      params=params)
            result = plan(problem, rng, clock=time.thread_time)
            spent += result.plan_ms
            if result.found:
                break
        if result is None:
            out.append(RobotPlan(rb.id, rb.priority, False, None, ideal, spent, tried,
                                 f"the time limit of {time_limit_s:g} s ran out"))
            on_plan(out[-1])
            moving.append(MovingDisc(rb.radius, Trajectory.stationary(0.0, *rb.source)))
            continue
        if result.trajectory is not None:  # standing at the source until it found its way
            waited = np.vstack([[0.0, *rb.source], result.trajectory.waypoints])
            trajectory = Trajectory(waited if t0 > 0 else result.trajectory.waypoints)
            moving.append(MovingDisc(rb.radius, trajectory, leaves_on_arrival=leaves))
        else:  # it waits where it is
            trajectory = None
            moving.append(MovingDisc(rb.radius, Trajectory.stationary(0.0, *rb.source)))
        out.append(RobotPlan(rb.id, rb.priority, result.found, result.arrival_time, ideal,
                             spent, tried, result.reason, trajectory))
        on_plan(out[-1])
    return out


#: How long ``rune plan`` plans a scenario at most, by default (wall time).
TIME_LIMIT_S = 120.0


def _line(r: RobotPlan) -> None:
    if r.found and r.arrival_s is not None:
        tries = f" ({r.attempts} attempts)" if r.attempts > 1 else ""
        print(f"{r.id} (priority {r.priority}): arrives at {r.arrival_s:.1f} s, ideal "
              f"{r.ideal_s:.1f} s (x{r.arrival_s / r.ideal_s:.2f}), planned in "
              f"{r.plan_ms:.0f} ms{tries}", flush=True)
    else:
        print(f"{r.id} (priority {r.priority}): no path in {r.attempts} attempts "
              f"({r.reason}), {r.plan_ms:.0f} ms", flush=True)


def report(scenario: Scenario, expansions: int | None = None,
           time_limit_s: float = TIME_LIMIT_S) -> int:
    """Plan the scenario, print a line per robot as it is planned and the summary line; 0 if
    all found a path."""
    plans = plan_scenario(scenario, expansions=expansions, time_limit_s=time_limit_s,
                          on_plan=_line)
    found = [r for r in plans if r.found and r.arrival_s is not None]
    ratio = max((r.arrival_s / r.ideal_s for r in found if r.arrival_s), default=float("nan"))
    print(f"plan: scenario={scenario.name} robots={len(plans)} found={len(found)} "
          f"arrival_over_ideal_max={ratio:.3f} "
          f"plan_ms_max={max((r.plan_ms for r in plans), default=0.0):.1f}")
    return 0 if len(found) == len(plans) else 1


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m robot.offline", description=__doc__)
    parser.add_argument("--expansions", type=int, default=None,
                        help="budget each plan in expansions, not CPU time (repeatable)")
    parser.add_argument("--problem", help="solve this one problem JSON file (-: stdin)")
    parser.add_argument("--time-limit", type=float, default=TIME_LIMIT_S, metavar="S",
                        help="plan for at most S seconds of wall time (default %(default)g)")
    args = parser.parse_args(argv)
    if args.problem:
        return run_plan_command(args.problem)
    return report(Scenario.from_json(json.load(sys.stdin)), args.expansions, args.time_limit)


if __name__ == "__main__":
    sys.exit(main())
