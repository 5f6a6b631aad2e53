"""Properties of planned trajectories, checked by an independent dense-sampling checker.

The checker below does not use the planner's code (no Trajectory, no CollisionWorld): it
interpolates waypoints with ``np.interp`` and measures centre distances at many instants, so a
mistake in the planner's closed-form geometry cannot hide in the test as well.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from robot.planner import BoxObstacle, Disc, MovingDisc, PlannerParams, PlanningProblem, plan
from runespace.metrics import turn_count
from runespace.trajectory import Trajectory

# ---------------------------------------------------------------------------------------------
# Independent checker


def _interp(w: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """Positions at ``ts`` of waypoints ``w`` ([t, x, y]); np.interp holds the ends."""
    if len(w) == 1:
        return np.repeat(w[:1, 1:], len(ts), axis=0)
    # np.interp needs strictly increasing x for repeated times: nudge duplicates apart.
    t = w[:, 0] + np.arange(len(w)) * 1e-12
    return np.column_stack([np.interp(ts, t, w[:, 1]), np.interp(ts, t, w[:, 2])])


def violations(w: np.ndarray, problem: PlanningProblem, dt: float = 0.02) -> list[str]:
    """Every broken promise of a returned trajectory ``w`` (empty list when it is valid)."""
    return _motion_violations(w, problem) + _contact_violations(w, problem, dt)


def _motion_violations(w: np.ndarray, problem: PlanningProblem) -> list[str]:
    out = []
    src, dst = np.asarray(problem.source), np.asarray(problem.destination)
    if abs(w[0, 0] - problem.t0) > 1e-9 or np.hypot(*(w[0, 1:] - src)) > 1e-9:
        out.append(f"does not start at the source at t0: {w[0]}")
    if np.hypot(*(w[-1, 1:] - dst)) > 1e-9:
        out.append(f"does not end at the destination: {w[-1]}")
    step_t = np.diff(w[:, 0])
    step_d = np.hypot(*np.diff(w[:, 1:], axis=0).T)
    if np.any(step_t < 0):
        out.append("time goes backwards")
    if np.any(step_d > problem.vmax * step_t * (1 + 1e-9) + 1e-9):
        out.append(f"faster than vmax: {np.max(step_d / np.maximum(step_t, 1e-12))}")
    return out


def _contact_violations(w: np.ndarray, problem: PlanningProblem, dt: float) -> list[str]:
    """Centre distances at dense instants (and every waypoint time), until all is still."""
    out = []
    horizon = max([w[-1, 0]] + [m.trajectory.waypoints[-1, 0] for m in problem.moving]) + 1.0
    if problem.hold_after_arrival is not None:
        horizon = w[-1, 0] + problem.hold_after_arrival
    key_times = [w[:, 0]] + [m.trajectory.waypoints[:, 0] for m in problem.moving]
    ts = np.unique(np.concatenate([np.arange(problem.t0, horizon + dt, dt), *key_times]))
    ts = ts[(ts >= problem.t0) & (ts <= horizon)]
    robot = _interp(w, ts)
    for d in problem.static:
        gap = np.hypot(*(robot - [d.x, d.y]).T) - (d.radius + problem.radius)
        if np.min(gap) < -1e-9:
            out.append(f"hits static disc {d} by {-np.min(gap):.4f} m")
    for shape in problem.shapes:
        gap = _polygon_gap(robot, _box_corners(shape)) - problem.radius
        if np.min(gap) < -1e-9:
            out.append(f"hits {shape} by {-np.min(gap):.4f} m")
    for i, m in enumerate(problem.moving):
        mw = np.asarray(m.trajectory.waypoints)
        gap = np.hypot(*(robot - _interp(mw, ts)).T) - (m.radius + problem.radius)
        if m.leaves_on_arrival:
            gap = gap[ts <= mw[-1, 0]]
        if len(gap) and np.min(gap) < -1e-9:
            out.append(f"hits moving obstacle {i} by {-np.min(gap):.4f} m")
    return out


def _box_corners(box: BoxObstacle) -> np.ndarray:
    a = np.radians(box.angle_deg)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [box.width / 2, box.height / 2]
    rot = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    return local @ rot + [box.x, box.y]


def _polygon_gap(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of every point to a convex polygon (0 inside)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    ap = points[:, None, :] - a[None, :, :]
    s = np.clip(np.sum(ap * ab, axis=2) / np.sum(ab * ab, axis=1), 0, 1)
    d = np.hypot(*(ap - s[:, :, None] * ab).transpose(2, 0, 1)).min(axis=1)
    cross = ab[None, :, 0] * ap[:, :, 1] - ab[None, :, 1] * ap[:, :, 0]
    inside = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
    return np.where(inside, 0.0, d)


# ---------------------------------------------------------------------------------------------
# Random problems


def _point(lo: float = 0.0, hi: float = 30.0) -> st.SearchStrategy[tuple[float, float]]:
    c = st.floats(lo, hi, allow_nan=False)
    return st.tuples(c, c)


@st.composite
def moving_discs(draw: st.DrawFn) -> MovingDisc:
    n = draw(st.integers(1, 4))
    times = np.cumsum([draw(st.floats(0.0, 30.0)) for _ in range(n)])
    pts = [draw(_point()) for _ in range(n)]
    w = np.column_stack([times, np.asarray(pts)])
    return MovingDisc(draw(st.floats(0.3, 1.5)), Trajectory(w), draw(st.booleans()))


@st.composite
def problems(draw: st.DrawFn) -> PlanningProblem:
    static = [
        Disc(*draw(_point()), draw(st.floats(0.3, 2.5))) for _ in range(draw(st.integers(0, 6)))
    ]
    moving = draw(st.lists(moving_discs(), max_size=4))
    boxes = [
        BoxObstacle(
            *draw(_point()),
            draw(st.floats(0.5, 5)),
            draw(st.floats(0.5, 5)),
            draw(st.floats(0, 90)),
        )
        for _ in range(draw(st.integers(0, 2)))
    ]
    hold = draw(st.sampled_from([None, 0.0, 5.0]))
    params = PlannerParams(
        algorithm=draw(st.sampled_from([1, 2])),
        t=5.0,  # the expansion count decides, so the test is repeatable on a busy machine
        max_expansions=draw(st.integers(20, 150)),
        shortcut=draw(st.booleans()),
        K=draw(st.integers(2, 10)),
        l=draw(st.floats(3.0, 40.0)),
    )
    return PlanningProblem(
        source=draw(_point()),
        destination=draw(_point()),
        radius=draw(st.floats(0.2, 1.0)),
        vmax=draw(st.floats(0.2, 2.0)),
        t0=draw(st.floats(0.0, 20.0)),
        static=tuple(static),
        moving=tuple(moving),
        shapes=tuple(boxes),
        hold_after_arrival=hold,
        params=params,
    )


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problem=problems(), seed=st.integers(0, 2**32 - 1))
def test_a_returned_trajectory_keeps_every_promise(problem: PlanningProblem, seed: int) -> None:
    result = plan(problem, np.random.default_rng(seed))
    event("found" if result.found else f"not found: {result.reason}")
    if not result.found:
        assert result.trajectory is None and result.reason
        return
    w = result.trajectory.waypoints
    assert result.arrival_time == pytest.approx(w[-1, 0])
    assert result.arrival_time >= problem.ideal_arrival - 1e-9
    assert violations(w, problem) == []


@settings(max_examples=25, deadline=None)
@given(src=_point(), dst=_point(), vmax=st.floats(0.1, 3.0), t0=st.floats(0, 100))
def test_an_empty_field_gives_the_straight_line_at_top_speed(
    src: tuple[float, float], dst: tuple[float, float], vmax: float, t0: float
) -> None:
    problem = PlanningProblem(source=src, destination=dst, vmax=vmax, t0=t0)
    result = plan(problem, np.random.default_rng(0))
    assert result.found
    assert result.arrival_time == pytest.approx(problem.ideal_arrival, abs=1e-9)
    assert violations(result.trajectory.waypoints, problem) == []


def test_the_checker_catches_a_collision_the_planner_would_avoid() -> None:
    problem = PlanningProblem(source=(0, 0), destination=(10, 0), static=(Disc(5, 0.5, 1.0),))
    straight = np.array([[0.0, 0.0, 0.0], [20.0, 10.0, 0.0]])
    assert any("static" in v for v in violations(straight, problem))
    too_fast = np.array([[0.0, 0.0, 0.0], [1.0, 10.0, 0.0]])
    assert any("vmax" in v for v in violations(too_fast, problem))
    # A box rotated by 45° reaches 1.41 m from its centre along the axes: 1.2 m + radius 1 hits.
    boxed = PlanningProblem(
        source=(0, 0), destination=(10, 0), shapes=(BoxObstacle(5, 2.2, 2, 2, 45),)
    )
    assert any("Box" in v for v in violations(straight, boxed))
    clear = PlanningProblem(
        source=(0, 0), destination=(10, 0), shapes=(BoxObstacle(5, 2.5, 2, 2, 0),)
    )
    assert violations(straight, clear) == []


def test_waiting_in_place_is_used_when_the_only_way_out_is_blocked_for_a_while() -> None:
    # The robot sits in a pocket of static discs; a moving disc plugs the exit until t = 30.
    angles = np.radians(range(30, 360, 30))  # the gap at 0° is the only one wide enough
    ring = [Disc(10 + 5 * np.cos(a), 10 + 5 * np.sin(a), 1.2) for a in angles]
    plug = MovingDisc(1.0, Trajectory([[0, 14.33, 10], [30, 14.33, 10], [40, 30, 30]]))
    problem = PlanningProblem(
        source=(10, 10),
        destination=(25, 10),
        static=tuple(ring),
        moving=(plug,),
        params=PlannerParams(t=10.0, max_expansions=3000),
    )
    result = plan(problem, np.random.default_rng(3))
    assert result.found, result.reason
    w = result.trajectory.waypoints
    assert violations(w, problem) == []
    assert w[-1, 0] > 30.0  # it could not leave before the plug did


# ---------------------------------------------------------------------------------------------
# Scenario 3 (thesis Table 6.6): ten robots, six obstacles, prioritized planning

SCENARIO3_ROBOTS = [  # (source, destination); priority grows with the index (rb10 highest)
    ((0.0, 30.0), (15.0, 0.0)),
    ((15.0, 30.0), (0.0, 15.0)),
    ((30.0, 30.0), (45.0, 0.0)),
    ((0.0, 15.0), (30.0, 0.0)),
    ((15.0, 15.0), (0.0, 30.0)),
    ((30.0, 15.0), (0.0, 0.0)),
    ((0.0, 0.0), (30.0, 15.0)),
    ((15.0, 0.0), (30.0, 15.0)),
    ((30.0, 0.0), (30.0, 30.0)),
    ((45.0, 0.0), (15.0, 30.0)),
]
SCENARIO3_OBSTACLES = tuple(
    Disc(x, y, 1.0) for x, y in [(10, 10), (10, 20), (20, 10), (20, 20), (40, 10), (40, 20)]
)


def _prioritized(algorithm: int, seed: int) -> list[tuple[PlanningProblem, np.ndarray]]:
    """Plan rb10 first, then each lower robot around the trajectories planned before it."""
    rng = np.random.default_rng(seed)
    planned: list[MovingDisc] = []
    out = []
    # The thesis' algorithms as written (no goal bias, no shortcut); the expansion count, not
    # the clock, ends each search, so the comparison is the same on a slow or busy machine.
    params = PlannerParams.thesis(algorithm=algorithm, t=60.0, max_expansions=400, l=15.0)
    for src, dst in reversed(SCENARIO3_ROBOTS):
        problem = PlanningProblem(
            source=src,
            destination=dst,
            static=SCENARIO3_OBSTACLES,
            moving=tuple(planned),
            hold_after_arrival=0.0,  # a robot leaves the field on arrival
            params=params,
        )
        result = plan(problem, rng)
        if result.found:
            planned.append(MovingDisc(1.0, result.trajectory, leaves_on_arrival=True))
            out.append((problem, result.trajectory.waypoints))
    return out


def test_algorithm2_turns_less_than_algorithm1_on_scenario3() -> None:
    runs = {alg: _prioritized(alg, seed=1) for alg in (1, 2)}
    for plans in runs.values():
        assert len(plans) >= 8  # nearly every robot finds a path
        for problem, w in plans:
            assert violations(w, problem, dt=0.05) == []
    turns = {alg: sum(turn_count(Trajectory(w)) for _, w in plans) for alg, plans in runs.items()}
    per_robot = {alg: turns[alg] / len(runs[alg]) for alg in runs}
    assert per_robot[2] < per_robot[1], turns
