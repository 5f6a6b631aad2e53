"""The planner of the thesis' section 3.2: one expansive tree in configuration-time space.

Algorithm 1 / Algorithm 2 (section 3.2.5): while the budget ``t`` lasts, run *Expansion* and
then *Connection1* (only newly added milestones within ``l`` of the destination try to link to
it) or *Connection2* (every newly added milestone tries); keep every path found and return the
one that arrives earliest.

*Expansion* (3.2.2): pick a milestone x with probability 1/w(x), sample K points y at distance
in (d_min, D_max) and register each with probability 1/w(y) if link(x, y) holds — the edge is
collision free against static and moving obstacles, which includes clearance(y) > 0. Time grows
along every edge and no edge is faster than ``vmax``: a sample is either a move at top speed, a
slower move, or waiting in place (zero distance, positive duration). Moving obstacles are the
trajectories of higher-priority robots and any other moving thing the robot knows of
(prioritized planning, 3.2.4). A connection reaches the destination at top speed and must also
leave the robot safe standing there for ``hold_after_arrival`` seconds (None: for ever).

Additions of this project (``PlannerParams.thesis()`` switches them all off):

* goal-directed expansion — ``greedy`` of the expansions start from a frontier milestone
  (one of the best by ``t + 2·dist/vmax``) instead of one drawn by 1/w(x), and ``goal_bias`` of
  the samples head for the destination, or past the static obstacle blocking the way to it.
  Among walls (any static shape) "dist" and "past" follow a guide, the shortest way round the
  static obstacles on a grid (``robot.planner.guide``): rooms are left through their doorways.
  Pure 1/w(x) expansion spreads evenly over configuration-time space and, measured on 100 m
  fields, reached the destination within 0.25 s in about two thirds of the problems only;
* a shortcut post-step re-times every better path with direct top-speed edges, and the winner
  is tightened toward straight lines (every new edge is checked, so the guarantees hold);
* early stops: a path within ``target_ratio`` of the straight-line ideal, or ``patience``
  expansions without a 1 % improvement; ``max_expansions`` bounds the work, and with a generous
  ``t`` the result then depends only on the seed, not on how fast or busy the machine is.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from robot.planner.collision import CollisionWorld, Disc, MovingDisc
from robot.planner.fcl_obstacles import StaticShape
from robot.planner.guide import Guide, guide_for
from robot.planner.roadmap import Roadmap
from robot.planner.smoothing import shortcut, tighten
from runespace import scenario
from runespace.trajectory import Trajectory

Array = NDArray[np.float64]
Clock = Callable[[], float]


@dataclass(frozen=True, slots=True)
class PlannerParams:
    """The planner's knobs.

    Thesis names: ``K`` samples per expansion, distances ``d_min``/``D_max`` (m), connection
    range ``l`` (m, Algorithm 1 only), budget ``t`` (s), ``algorithm`` 1 or 2. The rest are
    this project's: ``batch`` expansions share one batched collision check; ``goal_bias`` is
    the share of samples aimed at the destination (or past the static obstacle in the way) and
    ``greedy`` the share of expansions from a frontier milestone (best ``t + 2·dist/vmax``)
    instead of one drawn by 1/w(x); ``wait_probability``/``slow_probability`` make samples
    that wait in place or move slower than ``vmax``; ``time_weight`` scales time in the density
    grid; ``shortcut`` re-times found paths with direct edges; the search stops early when a
    path is within ``target_ratio`` of the straight-line ideal, or after ``patience``
    expansions without a 1 % improvement (None: never), or after ``max_expansions``.
    ``PlannerParams.thesis()`` switches the project's additions off.
    """

    K: int = 8
    d_min: float = 0.5
    D_max: float = 8.0
    l: float = 10.0  # noqa: E741 (the thesis' name)
    t: float = 0.25
    algorithm: int = 2
    batch: int = 4
    goal_bias: float = 0.5
    greedy: float = 0.5
    time_weight: float = 1.0
    wait_probability: float = 0.15
    slow_probability: float = 0.35
    shortcut: bool = True
    target_ratio: float = 1.0
    patience: int | None = 24
    max_expansions: int | None = None
    margin: float = 1e-6

    @classmethod
    def of(cls, planner: scenario.Planner, **overrides: float | int | bool | None
           ) -> PlannerParams:
        """A scenario's chapter-3 parameters (its ``k`` and ``d_max`` are K and D_max here),
        with the project's additions off when its ``setting`` is ``thesis``; ``overrides``
        replace any field, those of the scenario too."""
        given = {"K": planner.k, "d_min": planner.d_min, "D_max": planner.d_max, "l": planner.l,
                 "t": planner.t, "algorithm": planner.algorithm}
        if planner.setting == "thesis":
            return cls.thesis(**{**given, **overrides})
        return cls(**{**given, **overrides})  # type: ignore[arg-type]

    @classmethod
    def thesis(cls, **overrides: float | int | bool | None) -> PlannerParams:
        """Section 3.2 as written: 1/w(x) selection, unbiased samples, no shortcut, full budget."""
        plain = {"goal_bias": 0.0, "greedy": 0.0, "shortcut": False, "patience": None}
        return cls(**{**plain, **overrides})  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        if self.K < 1 or self.batch < 1:
            raise ValueError("K and batch must be at least 1")
        if not 0 <= self.d_min < self.D_max:
            raise ValueError("need 0 <= d_min < D_max")
        if self.l <= 0 or self.t <= 0:
            raise ValueError("l and t must be positive")
        if self.algorithm not in (1, 2):
            raise ValueError("algorithm must be 1 or 2")


@dataclass(frozen=True)
class PlanningProblem:
    """One robot's query: where it is, where it goes, and what it knows it must avoid."""

    source: tuple[float, float]
    destination: tuple[float, float]
    radius: float = 1.0
    vmax: float = 0.5
    t0: float = 0.0
    static: Sequence[Disc] = ()
    moving: Sequence[MovingDisc] = ()
    shapes: Sequence[StaticShape] = ()
    hold_after_arrival: float | None = None
    params: PlannerParams = field(default_factory=PlannerParams)

    @property
    def ideal_arrival(self) -> float:
        """Arrival time of the straight line at top speed (a lower bound)."""
        gap = np.subtract(self.destination, self.source)
        return self.t0 + float(np.hypot(*gap)) / self.vmax


@dataclass(frozen=True)
class PlanResult:
    """What ``plan`` returns; ``reason`` says why nothing was found.

    ``paths_found`` counts the successful connections (only those that could still beat the
    best arrival are tried), ``first_found_ms`` when the first path was found.
    """

    found: bool
    trajectory: Trajectory | None
    arrival_time: float | None
    plan_ms: float
    paths_found: int = 0
    milestones: int = 0
    expansions: int = 0
    first_found_ms: float | None = None
    reason: str = ""


@dataclass
class _Search:
    """Mutable state of one planning run (kept out of the public objects)."""

    problem: PlanningProblem
    world: CollisionWorld
    roadmap: Roadmap
    rng: np.random.Generator
    goal: Array
    guide: Guide | None = None
    best: Array | None = None
    best_raw: float = np.inf
    paths_found: int = 0
    expansions: int = 0
    since_improvement: int = 0
    started: float = 0.0
    first_found: float | None = None
    clock: Clock = time.perf_counter

    @property
    def best_arrival(self) -> float:
        return np.inf if self.best is None else float(self.best[-1, 0])


def plan(
    problem: PlanningProblem, rng: np.random.Generator, clock: Clock = time.perf_counter
) -> PlanResult:
    """Plan a collision-free timed path from ``problem.source`` (at t0) to its destination."""
    started = clock()
    world = CollisionWorld(
        problem.radius, problem.static, problem.moving, problem.shapes, problem.params.margin
    )
    source = np.asarray(problem.source, dtype=float)
    goal = np.asarray(problem.destination, dtype=float)
    reason = _infeasible(problem, world, source, goal)
    guide = None
    if not reason and problem.params.goal_bias + problem.params.greedy > 0:
        guide = guide_for(problem.radius, problem.static, problem.shapes, source, goal)
    roadmap = Roadmap(
        source, problem.t0, problem.vmax, problem.params.D_max, goal, problem.params.time_weight,
        to_goal=None if guide is None else guide.distance,
    )
    search = _Search(problem, world, roadmap, rng, goal, guide=guide, started=started,
                     clock=clock)
    if not reason:
        _run(search)
        if search.best is not None and problem.params.shortcut:  # once, on the winner
            search.best = tighten(search.best, world, problem.vmax, problem.hold_after_arrival)
        reason = "" if search.best is not None else "no path found within the budget"
    elapsed_ms = (clock() - started) * 1000.0
    best = search.best
    return PlanResult(
        found=best is not None,
        trajectory=None if best is None else Trajectory(best),
        arrival_time=None if best is None else float(best[-1, 0]),
        plan_ms=elapsed_ms,
        paths_found=search.paths_found,
        milestones=len(roadmap),
        expansions=search.expansions,
        first_found_ms=None
        if search.first_found is None
        else (search.first_found - started) * 1000.0,
        reason=reason,
    )


def _infeasible(problem: PlanningProblem, world: CollisionWorld, src: Array, dst: Array) -> str:
    """A reason why no path can exist, or "" (cheap checks that spare a hopeless search)."""
    if not world.points_free(src[None], np.array([problem.t0]))[0]:
        return "the source is in collision at t0"
    if not world.static_edges_free(dst[None], dst[None])[0]:
        return "the destination is blocked by a static obstacle"
    if problem.hold_after_arrival is None and problem.moving:
        # After every last waypoint only the obstacles that stay are left, and they stand still.
        settled = max(m.trajectory.end_time for m in problem.moving) + 1.0
        if not world.hold_free(dst, max(settled, problem.t0), None):
            return "a moving obstacle stays on the destination for ever"
    return ""


def _run(search: _Search) -> None:
    _connect(search, np.array([0]))  # the source is the first newly added milestone
    while not _done(search):
        _step(search)
        search.expansions += search.problem.params.batch
        search.since_improvement += search.problem.params.batch


def _done(search: _Search) -> bool:
    p = search.problem
    params = p.params
    if search.best is not None:
        ideal = p.ideal_arrival - p.t0
        if search.best_arrival - p.t0 <= params.target_ratio * ideal + 1e-9:
            return True
        if params.patience is not None and search.since_improvement >= params.patience:
            return True
    if params.max_expansions is not None and search.expansions >= params.max_expansions:
        return True
    return search.clock() - search.started >= params.t


def _step(search: _Search) -> None:
    """``batch`` *Expansion* steps, then *Connection* of what they registered.

    Both go to the collision checker as one batch — the expansion edges x → y, the connection
    edges y → destination and the stays there — because numpy's per-call cost dominates at
    these sizes. A connection only counts if its milestone's own edge was free.
    """
    p, rm = search.problem, search.roadmap
    px, tx, y, ty, parent = _samples(search)
    n = len(ty)
    if n == 0:
        return
    ci, arrival = _connection_candidates(search, y, ty)
    m = len(ci)
    goal = np.repeat(search.goal[None], m, 0)
    stay = np.full(m, np.inf) if p.hold_after_arrival is None else arrival + p.hold_after_arrival
    free = search.world.edges_free(
        np.vstack([px, y[ci], goal]),
        np.concatenate([tx, ty[ci], arrival]),
        np.vstack([y, goal, goal]),
        np.concatenate([ty, arrival, stay]),
    )
    link = free[:n]
    milestone = np.full(n, -1)
    milestone[link] = rm.add(y[link], ty[link], parent[link])
    reaches = link[ci] & free[n : n + m] & free[n + m :]
    for j, t_arrive in zip(ci[reaches], arrival[reaches], strict=True):
        _register(search, int(milestone[j]), float(t_arrive))


def _samples(search: _Search) -> tuple[Array, Array, Array, Array, NDArray[np.int64]]:
    """``batch`` × K candidate edges x → y that passed the 1/w(y) draw (not yet checked).

    Each step picks its own x (by 1/w(x), or from the frontier) and samples its own K points;
    batching only amortises numpy's per-call cost.
    """
    p, rm, rng = search.problem, search.roadmap, search.rng
    params = p.params
    greedy = rng.random(params.batch) < params.greedy
    xs = np.array([rm.pick_promising(rng) if g else rm.pick(rng) for g in greedy])
    n = len(xs) * params.K
    parent = np.repeat(xs, params.K)
    px, tx = rm.positions[parent], rm.times[parent]
    dist = rng.uniform(params.d_min, params.D_max, n)
    heading = rng.uniform(0.0, 2 * np.pi, n)
    # Goal bias: some samples head for the destination (±15°), or past the static obstacle
    # that blocks the straight line to it (along the guide, among walls), instead of taking a
    # random heading.
    aim, reach_aim = _aim(search, rm.positions[xs])
    aim = np.repeat(aim, params.K) + rng.uniform(-0.26, 0.26, n)
    aimed = rng.random(n) < params.goal_bias
    heading = np.where(aimed, aim, heading)
    # Aimed samples go to the far half of the annulus: progress, not density, is their point;
    # along a guide, not past its aim point (the way may turn there, at a doorway).
    far = np.maximum(dist, rng.uniform(0.5, 1.0, n) * params.D_max)
    far = np.minimum(far, np.maximum(np.repeat(reach_aim, params.K), params.d_min))
    dist = np.where(aimed, far, dist)
    wait = rng.random(n) < params.wait_probability
    slow = rng.random(n) < params.slow_probability
    speed = np.where(slow, p.vmax * rng.uniform(0.2, 1.0, n), p.vmax)
    reach = np.where(wait, 0.0, dist)
    y = px + reach[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
    # The duration is at least dist / vmax, so no edge is faster than the robot can go.
    ty = tx + np.where(wait, dist / p.vmax, dist / speed)
    keep = rng.random(n) < 1.0 / (rm.neighbours(y, ty) + 1)
    # Branch and bound: a milestone that cannot beat the best arrival found is not worth a check.
    keep &= ty + np.hypot(*(search.goal - y).T) / p.vmax < search.best_raw
    return px[keep], tx[keep], y[keep], ty[keep], parent[keep]


def _connection_candidates(
    search: _Search, pos: Array, t: Array
) -> tuple[NDArray[np.int64], Array]:
    """Which new milestones try link(x, destination), and when each would arrive.

    Connection1 (Algorithm 1): those within ``l`` of the destination; Connection2: all. Either
    way only a connection that could beat the best arrival so far is worth checking.
    """
    p = search.problem
    gap = np.hypot(*(search.goal - pos).T)
    arrival = t + gap / p.vmax
    tries = arrival < search.best_raw
    if p.params.algorithm == 1:
        tries &= gap < p.params.l
    idx = np.flatnonzero(tries)
    return idx, arrival[idx]


def _aim(search: _Search, px: Array) -> tuple[Array, Array]:
    """Heading from each ``px`` toward the goal, or past the first static obstacle in the way,
    and how far the aim point is (inf: the goal itself).

    Among discs the detour point lies beside the blocking circle, on the side of the line away
    from its centre (flipped at random a third of the time, so both ways round get explored).
    Among shapes (walls, doorways) it is the guide's point a few metres along its way.
    """
    goal = np.repeat(search.goal[None], len(px), 0)
    centre, reach = search.world.first_static_blockers(px, goal)
    target = goal.copy()
    far = np.full(len(px), np.inf)
    blocked = np.isfinite(reach)
    if blocked.any() and search.guide is not None:
        target[blocked] = search.guide.aim(px[blocked])
        far[blocked] = np.hypot(*(target[blocked] - px[blocked]).T)
    elif blocked.any():
        u = goal[blocked] - px[blocked]
        normal = (
            np.column_stack([-u[:, 1], u[:, 0]])
            / np.maximum(np.hypot(u[:, 0], u[:, 1]), 1e-12)[:, None]
        )
        rel = centre[blocked] - px[blocked]
        side = -np.sign(np.sum(rel * normal, axis=1) + 1e-12)
        side = np.where(search.rng.random(len(side)) < 1 / 3, -side, side)
        target[blocked] = centre[blocked] + (side * (reach[blocked] + 0.5))[:, None] * normal
    d = target - px
    return np.arctan2(d[:, 1], d[:, 0]), far


def _connect(search: _Search, new: NDArray[np.int64]) -> None:
    """*Connection1* or *Connection2* for milestones already registered (the source)."""
    p, rm = search.problem, search.roadmap
    ci, arrival = _connection_candidates(search, rm.positions[new], rm.times[new])
    if len(ci) == 0:
        return
    pos, t = rm.positions[new[ci]], rm.times[new[ci]]
    goal = np.repeat(search.goal[None], len(ci), 0)
    stay = (
        np.full(len(ci), np.inf) if p.hold_after_arrival is None else arrival + p.hold_after_arrival
    )
    ok = search.world.edges_free(
        np.vstack([pos, goal]),
        np.concatenate([t, arrival]),
        np.vstack([goal, goal]),
        np.concatenate([arrival, stay]),
    )
    ok = ok[: len(ci)] & ok[len(ci) :]
    for i in np.flatnonzero(ok):
        _register(search, int(new[ci[i]]), float(arrival[i]))


def _register(search: _Search, milestone: int, arrival: float) -> None:
    search.paths_found += 1
    if arrival >= search.best_raw:
        return
    search.best_raw = arrival
    path = np.vstack([search.roadmap.path_to(milestone), [arrival, *search.goal]])
    if search.problem.params.shortcut:
        p = search.problem
        path = shortcut(path, search.world, p.vmax, p.hold_after_arrival)
    if search.first_found is None:
        search.first_found = search.clock()
    # Patience restarts only on a real improvement (1 % of the travel time), not on crumbs.
    p = search.problem
    if path[-1, 0] < search.best_arrival - 0.01 * (p.ideal_arrival - p.t0):
        search.since_improvement = 0
    if path[-1, 0] < search.best_arrival:
        search.best = path
