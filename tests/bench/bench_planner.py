"""Benchmark: the thesis planner (robot.planner) against OMPL's EST and ST-RRT* and against ORCA.

Same problems, same machine, same exact collision primitive (robot.planner's closed-form
disc checks) inside every planner's validity checks, so the numbers compare search strategies,
not geometry code. Each problem is one robot (radius 1 m, 0.5 m/s, thesis Table 6.3) crossing a
square field with static discs (radius 1–2 m, like scenarios 4/5) and other robots driving
straight lines at up to 0.5 m/s and then standing at their destinations (higher-priority
trajectories, i.e. moving obstacles). Every returned path is re-checked by the exact checker;
a path that collides counts as a failure.

Two families of problems: ``field`` (40 static discs, 30 moving robots, 100 m field: the
target case) and ``small`` (scenario-3-like: 6 discs, 9 moving robots, 45 m). Measured per
method: planning time (median, p95; for ORCA the time of one 0.25 s step), success (over the
problems some method solved, or a 2 s run of our planner solves), and arrival ÷ straight-line
ideal (median over the successes). The last line reports the ``field`` family.

Run: ``.cache/bench-venv/bin/python tests/bench/bench_planner.py [--family F] [--problems N]``
(the bench venv has ompl==1.7.0 and pyrvo; without them those rows say "n/a"). OMPL's
interpreter crashes at exit unless the script ends with ``os._exit(0)``, which it does.
Last line: ``planner: problems=<n> success=<f> plan_p95_ms=<x> arrival_over_ideal_median=<y>
ststar_median=<z>``.
"""

from __future__ import annotations

import argparse
import bisect
import math
import os
import random
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from robot.planner import (
    CollisionWorld,
    Disc,
    MovingDisc,
    PlannerParams,
    PlanningProblem,
    plan,
    trajectory_collides,
)
from runespace.trajectory import Trajectory

ROBOT_RADIUS, VMAX = 1.0, 0.5
ORCA_INFLATE_M = 0.5
#: Problem families: (name, static discs, moving robots, field side in m, problems).
FAMILIES = {
    "field": (40, 30, 100.0, 30),  # the target case: 40 static obstacles, 30 moving robots
    "small": (6, 9, 45.0, 20),  # scenario-3-like (thesis Table 6.6): 10 robots, 6 obstacles
}


@dataclass
class Outcome:
    found: bool
    arrival: float | None
    plan_ms: float  # wall clock, as every method's budget is
    cpu_ms: float | None = None  # this process's CPU time (ours only): shows the machine's load


@dataclass
class Tally:
    name: str
    outcomes: list[Outcome | None] = field(default_factory=list)  # None: method not available


# --------------------------------------------------------------------------------- problems


def _clear(p: np.ndarray, discs: list[tuple[float, float, float]], slack: float) -> bool:
    return all(math.hypot(p[0] - x, p[1] - y) > r + ROBOT_RADIUS + slack for x, y, r in discs)


def make_problem(
    rng: np.random.Generator, n_static: int, n_moving: int, size: float, budget: float
) -> PlanningProblem:
    """A random crossing of a square field (side ``size``) that is clear at start and end."""
    static = [Disc(*rng.uniform(0, size, 2), rng.uniform(1.0, 2.0)) for _ in range(n_static)]
    moving = []
    for _ in range(n_moving):
        a, b = rng.uniform(0, size, 2), rng.uniform(0, size, 2)
        speed = rng.uniform(0.3, VMAX)
        moving.append(
            MovingDisc(ROBOT_RADIUS, Trajectory([[0, *a], [np.hypot(*(b - a)) / speed, *b]]))
        )
    at_start = [(d.x, d.y, d.radius) for d in static] + [
        (*m.trajectory.points[0], m.radius) for m in moving
    ]
    at_end = [(d.x, d.y, d.radius) for d in static] + [
        (*m.trajectory.points[-1], m.radius) for m in moving
    ]
    while True:
        src, dst = rng.uniform(0, size, 2), rng.uniform(0, size, 2)
        if np.hypot(*(dst - src)) < 0.5 * size:
            continue
        if _clear(src, at_start, 0.5) and _clear(dst, at_end, 0.5):
            break
    return PlanningProblem(
        source=tuple(src),
        destination=tuple(dst),
        radius=ROBOT_RADIUS,
        vmax=VMAX,
        static=tuple(static),
        moving=tuple(moving),
        params=PlannerParams(t=budget),
    )


def valid(problem: PlanningProblem, w: np.ndarray, tol_m: float = 0.5) -> bool:
    """Exact re-check of a returned path (start, speed, collisions, reaching the goal)."""
    if np.hypot(*(w[0, 1:] - problem.source)) > 1e-6:
        return False
    if np.hypot(*(w[-1, 1:] - problem.destination)) > tol_m:
        return False
    dt = np.diff(w[:, 0])
    dist = np.hypot(*np.diff(w[:, 1:], axis=0).T)
    if np.any(dt < -1e-9) or np.any(dist > VMAX * dt * (1 + 1e-6) + 1e-6):
        return False
    return not trajectory_collides(
        Trajectory(w), problem.static, problem.moving, problem.radius, hold_after_arrival=None
    )


# --------------------------------------------------------------------------------- methods


def run_ours(problem: PlanningProblem, seed: int) -> Outcome:
    cpu = time.process_time()
    result = plan(problem, np.random.default_rng(seed))
    cpu_ms = (time.process_time() - cpu) * 1000
    ok = result.found and valid(problem, result.trajectory.waypoints, tol_m=1e-9)
    return Outcome(ok, result.arrival_time if ok else None, result.plan_ms, cpu_ms)


def _scalar_point_check(problem: PlanningProblem) -> Callable[[float, float, float], bool]:
    """A pure-Python point-in-time check: numpy's call overhead dwarfs one point's work."""
    static = [(d.x, d.y, (d.radius + problem.radius) ** 2) for d in problem.static]
    moving = [
        (
            m.trajectory.times.tolist(),
            m.trajectory.points.tolist(),
            (m.radius + problem.radius) ** 2,
        )
        for m in problem.moving
    ]

    def free(x: float, y: float, t: float) -> bool:
        for cx, cy, r2 in static:
            if (x - cx) ** 2 + (y - cy) ** 2 < r2:
                return False
        for ts, pts, r2 in moving:
            i = bisect.bisect_right(ts, t) - 1
            if i < 0:
                ox, oy = pts[0]
            elif i >= len(ts) - 1:
                ox, oy = pts[-1]
            else:
                f = (t - ts[i]) / (ts[i + 1] - ts[i])
                ox = pts[i][0] + f * (pts[i + 1][0] - pts[i][0])
                oy = pts[i][1] + f * (pts[i + 1][1] - pts[i][1])
            if (x - ox) ** 2 + (y - oy) ** 2 < r2:
                return False
        return True

    return free


def _ompl_setup(problem: PlanningProblem, size: float):
    from ompl import base as ob
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_NONE)
    world = CollisionWorld(problem.radius, problem.static, problem.moving)
    vector = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(-5.0)
    bounds.setHigh(size + 5.0)
    vector.setBounds(bounds)
    space = ob.SpaceTimeStateSpace(vector, problem.vmax)
    si = ob.SpaceInformation(space)

    def xyt(s) -> tuple[float, float, float]:
        return s[0][0], s[0][1], space.getStateTime(s)

    point_free = _scalar_point_check(problem)

    def state_ok(s) -> bool:
        x, y, t = xyt(s)
        return t >= 0 and point_free(x, y, t)

    class Motion(ob.MotionValidator):
        """Time must grow, speed ≤ vmax, and the edge is checked exactly (closed form)."""

        def checkMotion(self, s1, s2) -> bool:
            (x1, y1, t1), (x2, y2, t2) = xyt(s1), xyt(s2)
            if t2 <= t1 or math.hypot(x2 - x1, y2 - y1) > problem.vmax * (t2 - t1):
                return False
            return world.edge_free(np.array([x1, y1]), t1, np.array([x2, y2]), t2)

    si.setStateValidityChecker(ob.StateValidityCheckerFn(state_ok))
    motion = Motion(si)
    si.setMotionValidator(motion)
    si.setup()
    return ob, space, si, xyt, motion


def _ompl_path(pdef, xyt) -> np.ndarray:
    path = pdef.getSolutionPath()
    return np.array(
        [
            [xyt(path.getState(i))[2], *xyt(path.getState(i))[:2]]
            for i in range(path.getStateCount())
        ]
    )


def run_ststar(problem: PlanningProblem, seed: int, size: float) -> Outcome:
    from ompl import geometric as og
    from ompl import util as ou

    ou.RNG.setSeed(seed + 1)
    ob, space, si, xyt, _ = _ompl_setup(problem, size)
    pdef = ob.ProblemDefinition(si)
    start, goal = ob.State(space), ob.State(space)
    start()[0][0], start()[0][1] = problem.source
    goal()[0][0], goal()[0][1] = problem.destination
    pdef.setStartAndGoalStates(start, goal)
    planner = og.STRRTstar(si)
    planner.setRange(5.0)
    planner.setProblemDefinition(pdef)
    planner.setup()
    t0 = time.perf_counter()
    solved = planner.solve(problem.params.t)
    ms = (time.perf_counter() - t0) * 1000
    if not (solved and pdef.hasExactSolution()):
        return Outcome(False, None, ms)
    w = _ompl_path(pdef, xyt)
    ok = valid(problem, w)
    return Outcome(ok, float(w[-1, 0]) if ok else None, ms)


def _est_goal(ob, si, problem: PlanningProblem, rnd: random.Random) -> type:
    """EST needs a sampleable goal: the destination at a time between 1 and 2 × the ideal."""
    gx, gy = problem.destination
    ideal = problem.ideal_arrival

    class Goal(ob.GoalSampleableRegion):
        def __init__(self) -> None:
            super().__init__(si)
            self.setThreshold(0.5)

        def distanceGoal(self, s) -> float:
            return math.hypot(s[0][0] - gx, s[0][1] - gy)

        def sampleGoal(self, s) -> None:
            s[0][0], s[0][1] = gx, gy
            s[1].position = ideal * rnd.uniform(1.0, 2.0)

        def maxSampleCount(self) -> int:
            return 1 << 30

    return Goal


def run_est_restarted(problem: PlanningProblem, seed: int, size: float) -> Outcome:
    """OMPL's EST has no time objective: restart it until the budget is spent, keep the best."""
    from ompl import geometric as og
    from ompl import util as ou

    ou.RNG.setSeed(seed + 1)
    ob, space, si, xyt, _ = _ompl_setup(problem, size)
    goal_type = _est_goal(ob, si, problem, random.Random(seed))

    best: np.ndarray | None = None
    t0 = time.perf_counter()
    while (left := problem.params.t - (time.perf_counter() - t0)) > 0.005:
        pdef = ob.ProblemDefinition(si)
        start = ob.State(space)
        start()[0][0], start()[0][1] = problem.source
        pdef.addStartState(start)
        pdef.setGoal(goal_type())
        planner = og.EST(si)
        planner.setRange(5.0)
        planner.setProblemDefinition(pdef)
        planner.setup()
        if planner.solve(left) and pdef.hasExactSolution():
            w = _ompl_path(pdef, xyt)
            if valid(problem, w) and (best is None or w[-1, 0] < best[-1, 0]):
                best = w
    ms = (time.perf_counter() - t0) * 1000
    return Outcome(best is not None, None if best is None else float(best[-1, 0]), ms)


def _orca_world(problem: PlanningProblem, step: float, times: np.ndarray):
    import pyrvo

    sim = pyrvo.RVOSimulator()
    sim.set_time_step(step)
    sim.set_agent_defaults(15.0, 10, 5.0, 5.0, problem.radius, problem.vmax, (0.0, 0.0))
    me = sim.add_agent(tuple(problem.source))
    for d in problem.static:  # static discs as polygons: RVO2 treats those as non-reciprocal
        corner = d.radius / math.cos(math.pi / 8) + 0.01
        angles = np.arange(8) * math.pi / 4
        sim.add_obstacle([(d.x + corner * math.cos(a), d.y + corner * math.sin(a)) for a in angles])
    sim.process_obstacles()
    tracks = []
    for m in problem.moving:
        k = sim.add_agent(tuple(m.trajectory.points[0]))
        sim.set_agent_radius(k, m.radius + ORCA_INFLATE_M)
        pos = m.trajectory.positions_at(times)
        tracks.append((k, pos, np.diff(pos, axis=0) / step))
    return sim, me, tracks


def run_orca(problem: PlanningProblem, seed: int, step: float = 0.25) -> Outcome:
    """ORCA (RVO2) steering the robot step by step; obstacles are agents that follow their paths.

    ORCA is reactive, so its "planning time" is the compute time of one 0.25 s step. It assumes
    the others share the avoidance, which moving obstacles that follow fixed paths do not do;
    their radius is inflated by ``ORCA_INFLATE_M`` to make up for part of that.
    """
    limit = 3.0 * problem.ideal_arrival
    times = np.arange(0.0, limit + 2 * step, step)
    sim, me, tracks = _orca_world(problem, step, times)
    goal = np.asarray(problem.destination)
    w = [[0.0, *problem.source]]
    spent = 0.0
    for i, t in enumerate(times[:-1]):
        here = np.array(sim.get_agent_position(me).to_tuple())
        gap = goal - here
        dist = float(np.hypot(*gap))
        if dist < 1e-3 or t >= limit:
            break
        t0 = time.perf_counter()
        v = gap / dist * min(problem.vmax, dist / step)
        sim.set_agent_pref_velocity(me, tuple(v))
        for k, pos, vel in tracks:  # the obstacles do not react: they are told where to be
            sim.set_agent_position(k, tuple(pos[i]))
            sim.set_agent_velocity(k, tuple(vel[i]))
            sim.set_agent_pref_velocity(k, tuple(vel[i]))
            sim.set_agent_max_speed(k, float(np.hypot(*vel[i])) + 1e-9)
        sim.do_step()
        spent += time.perf_counter() - t0
        w.append([t + step, *sim.get_agent_position(me).to_tuple()])
    arr = np.array(w)
    ok = valid(problem, arr, tol_m=0.05)
    per_step_ms = spent * 1000 / max(len(w) - 1, 1)
    return Outcome(ok, float(arr[-1, 0]) if ok else None, per_step_ms)


# --------------------------------------------------------------------------------- report


def _available(module: str) -> bool:
    try:
        __import__(module)
    except ImportError:
        return False
    return True


def _row(tally: Tally, solvable: list[int], ideals: list[float]) -> dict[str, float | str]:
    if not tally.outcomes or any(o is None for o in tally.outcomes):
        return {"success": "n/a", "p50": "n/a", "p95": "n/a", "ratio": "n/a"}
    outs = [tally.outcomes[i] for i in solvable]
    times = [o.plan_ms for o in tally.outcomes if o is not None]
    ratios = [o.arrival / ideals[i] for i, o in zip(solvable, outs, strict=True) if o.found]
    return {
        "success": sum(o.found for o in outs) / max(len(outs), 1),
        "p50": float(np.median(times)),
        "p95": float(np.percentile(times, 95)),
        "ratio": float(np.median(ratios)) if ratios else float("nan"),
    }


def _fmt(v: float | str, spec: str) -> str:
    return v if isinstance(v, str) else format(v, spec)


def _methods(size: float) -> list[tuple[Tally, Callable[[PlanningProblem, int], Outcome] | None]]:
    have_ompl, have_rvo = _available("ompl"), _available("pyrvo")
    return [
        (Tally("ours (Algorithm 2)"), run_ours),
        (Tally("ours (Algorithm 1)"), lambda p, s: run_ours(_alg1(p), s)),
        (
            Tally("OMPL EST restarted"),
            (lambda p, s: run_est_restarted(p, s, size)) if have_ompl else None,
        ),
        (Tally("OMPL ST-RRT*"), (lambda p, s: run_ststar(p, s, size)) if have_ompl else None),
        (Tally("ORCA (per 0.25 s step)"), run_orca if have_rvo else None),
    ]


def run_family(name: str, n: int | None, budget: float, seed: int) -> dict[str, dict]:
    """Every method on the same problems of one family; prints and returns the table."""
    n_static, n_moving, size, default_n = FAMILIES[name]
    rng = np.random.default_rng(seed)
    count = default_n if n is None else n
    problems = [make_problem(rng, n_static, n_moving, size, budget) for _ in range(count)]
    methods = _methods(size)
    for i, problem in enumerate(problems):
        for tally, fn in methods:
            tally.outcomes.append(None if fn is None else fn(problem, seed * 1000 + i))
    solvable = _solvable(problems, [t for t, _ in methods], seed)
    ideals = [p.ideal_arrival for p in problems]
    print(
        f"\n[{name}] {count} problems: {n_static} static discs, {n_moving} moving robots, "
        f"{size:g} m field, budget {budget:g} s; {len(solvable)} solvable; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )
    print(f"{'method':24} {'success':>8} {'p50 ms':>8} {'p95 ms':>8} {'arrival/ideal':>14}")
    rows = {t.name: _row(t, solvable, ideals) for t, _ in methods}
    for label, r in rows.items():
        print(
            f"{label:24} {_fmt(r['success'], '8.3f'):>8} {_fmt(r['p50'], '8.1f'):>8} "
            f"{_fmt(r['p95'], '8.1f'):>8} {_fmt(r['ratio'], '14.3f'):>14}"
        )
    cpu = [o.cpu_ms for o in methods[0][0].outcomes if o is not None and o.cpu_ms is not None]
    print(
        f"ours (Algorithm 2) CPU time per query: p50 {np.median(cpu):.1f} ms, "
        f"p95 {np.percentile(cpu, 95):.1f} ms (wall-clock figures include waiting for a CPU)"
    )
    return {"rows": rows, "problems": count}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", type=int, default=None, help="per family (default: 30 / 20)")
    ap.add_argument("--budget", type=float, default=0.25, help="seconds per query (every method)")
    ap.add_argument("--family", choices=[*FAMILIES, "all"], default="all")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    names = list(FAMILIES) if args.family == "all" else [args.family]
    results = {name: run_family(name, args.problems, args.budget, args.seed) for name in names}
    main_family = results.get("field") or results[names[0]]
    ours, ststar = main_family["rows"]["ours (Algorithm 2)"], main_family["rows"]["OMPL ST-RRT*"]
    print(
        f"planner: problems={main_family['problems']} success={_fmt(ours['success'], '.3f')} "
        f"plan_p95_ms={_fmt(ours['p95'], '.1f')} "
        f"arrival_over_ideal_median={_fmt(ours['ratio'], '.3f')} "
        f"ststar_median={_fmt(ststar['ratio'], '.3f')}",
        flush=True,
    )
    return 0


def _alg1(problem: PlanningProblem) -> PlanningProblem:
    return replace(problem, params=replace(problem.params, algorithm=1))


def _solvable(problems: list[PlanningProblem], tallies: list[Tally], seed: int) -> list[int]:
    """Problems some method solved, or that a long run of our planner solves."""
    out = []
    for i, problem in enumerate(problems):
        if any(t.outcomes[i] is not None and t.outcomes[i].found for t in tallies):
            out.append(i)
            continue
        long = replace(problem, params=replace(problem.params, t=2.0, patience=None))
        if run_ours(long, seed + 7).found:
            out.append(i)
    return out


if __name__ == "__main__":
    code = main(sys.argv[1:])
    sys.stdout.flush()
    os._exit(code)  # OMPL's interpreter crashes at exit otherwise
