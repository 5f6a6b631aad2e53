"""Behaviour of the search itself: connections, budgets, repeatability, post-steps."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from robot.planner import (
    CollisionWorld,
    Disc,
    MovingDisc,
    PlannerParams,
    PlanningProblem,
    plan,
    shortcut,
    trajectory_collides,
)
from runespace.trajectory import Trajectory

CROSSING = PlanningProblem(
    source=(-20, 20),
    destination=(20, -20),
    static=(Disc(0, 0, 1.0), Disc(-6, 4, 1.5), Disc(8, -10, 1.0)),
    moving=(MovingDisc(1.0, Trajectory([[0, 20, -20], [113, -20, 20]])),),
)


def _with(problem: PlanningProblem, **params: object) -> PlanningProblem:
    return replace(problem, params=replace(problem.params, **params))


def test_the_same_seed_and_expansion_count_give_the_same_path() -> None:
    problem = _with(CROSSING, t=60.0, max_expansions=200, patience=None)
    a = plan(problem, np.random.default_rng(5))
    b = plan(problem, np.random.default_rng(5))
    c = plan(problem, np.random.default_rng(6))
    assert a.found and np.array_equal(a.trajectory.waypoints, b.trajectory.waypoints)
    assert not np.array_equal(a.trajectory.waypoints, c.trajectory.waypoints)


def test_algorithm2_tries_the_destination_from_the_source_algorithm1_only_within_l() -> None:
    open_field = PlanningProblem(source=(0, 0), destination=(50, 0))
    direct = plan(_with(open_field, algorithm=2, max_expansions=0), np.random.default_rng(0))
    assert direct.found and direct.arrival_time == pytest.approx(100.0)
    far = plan(_with(open_field, algorithm=1, l=10.0, max_expansions=0), np.random.default_rng(0))
    assert not far.found  # 50 m > l, and no expansion was allowed
    near = plan(_with(open_field, algorithm=1, l=60.0, max_expansions=0), np.random.default_rng(0))
    assert near.found


def test_the_budget_bounds_the_planning_time() -> None:
    ticks = iter(np.arange(0.0, 1e6, 0.01))  # a fake clock: 10 ms per reading
    walled = _with(
        PlanningProblem(
            source=(0, 0),
            destination=(30, 0),
            static=tuple(Disc(15, y, 1.0) for y in np.arange(-60, 61, 2.0)),  # a wall
        ),
        t=0.5,
    )
    result = plan(walled, np.random.default_rng(0), clock=lambda: float(next(ticks)))
    assert not result.found and result.reason == "no path found within the budget"
    assert 500 <= result.plan_ms <= 600


def test_infeasible_starts_and_ends_are_reported_without_searching() -> None:
    on_robot = PlanningProblem(source=(0, 0), destination=(9, 9), static=(Disc(0.5, 0, 1.0),))
    r = plan(on_robot, np.random.default_rng(0))
    assert not r.found and "source" in r.reason and r.expansions == 0
    parked = MovingDisc(1.0, Trajectory([[0, 30, 30], [10, 9, 9]]))
    blocked_end = PlanningProblem(source=(0, 0), destination=(9, 9), moving=(parked,))
    r = plan(_with(blocked_end, max_expansions=40), np.random.default_rng(0))
    assert not r.found and "for ever" in r.reason and r.expansions == 0  # it parks there
    gone = MovingDisc(1.0, parked.trajectory, leaves_on_arrival=True)
    r = plan(
        _with(replace(blocked_end, moving=(gone,)), max_expansions=40), np.random.default_rng(0)
    )
    assert r.found  # if the other robot leaves the field on arrival, the way is free


def test_the_earliest_arrival_of_all_paths_found_is_returned() -> None:
    problem = _with(CROSSING, t=60.0, max_expansions=400, patience=None, shortcut=False)
    result = plan(problem, np.random.default_rng(2))
    assert result.paths_found > 1
    w = result.trajectory.waypoints
    assert result.arrival_time == w[-1, 0] >= problem.ideal_arrival
    assert not trajectory_collides(result.trajectory, problem.static, problem.moving, 1.0)


def test_shortcut_never_returns_a_slower_or_unsafe_path() -> None:
    raw_problem = _with(CROSSING, shortcut=False, t=60.0, max_expansions=300, patience=None)
    world = CollisionWorld(1.0, CROSSING.static, CROSSING.moving)
    for seed in range(5):
        raw = plan(raw_problem, np.random.default_rng(seed))
        assert raw.found
        short = shortcut(raw.trajectory.waypoints, world, 0.5, None)
        assert short[-1, 0] <= raw.arrival_time
        assert len(short) <= len(raw.trajectory)
        assert not trajectory_collides(Trajectory(short), CROSSING.static, CROSSING.moving, 1.0)


def test_the_thesis_preset_switches_the_additions_off() -> None:
    p = PlannerParams.thesis(algorithm=1, l=15.0)
    assert (p.goal_bias, p.greedy, p.shortcut, p.patience) == (0.0, 0.0, False, None)
    assert p.algorithm == 1 and p.l == 15.0
    with pytest.raises(ValueError):
        PlannerParams(d_min=5.0, D_max=5.0)
    with pytest.raises(ValueError):
        PlannerParams(algorithm=3)
