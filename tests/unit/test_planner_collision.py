"""The closed-form collision checks against brute-force sampling, and the FCL shapes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot.planner import (
    BoxObstacle,
    CollisionWorld,
    Disc,
    MovingDisc,
    PolygonObstacle,
    trajectory_collides,
)
from runespace.trajectory import Trajectory

coord = st.floats(-20, 20, allow_nan=False)
point = st.tuples(coord, coord)


def _sampled_gap(
    p0: np.ndarray, ta: float, p1: np.ndarray, tb: float, obstacle: np.ndarray, n: int = 10001
) -> float:
    """Smallest centre distance over the edge by dense sampling (np.interp holds the ends)."""
    ts = np.linspace(ta, tb, n)
    f = (ts - ta) / (tb - ta) if tb > ta else np.zeros_like(ts)
    robot = p0 + f[:, None] * (p1 - p0)
    t_obs = obstacle[:, 0] + np.arange(len(obstacle)) * 1e-12
    obs = np.column_stack(
        [np.interp(ts, t_obs, obstacle[:, 1]), np.interp(ts, t_obs, obstacle[:, 2])]
    )
    return float(np.min(np.hypot(*(robot - obs).T)))


@settings(max_examples=150, deadline=None)
@given(
    a=point,
    b=point,
    ta=st.floats(0, 50),
    dur=st.floats(0.1, 50),
    obstacle=st.lists(st.tuples(st.floats(0, 100), coord, coord), min_size=1, max_size=5),
    r=st.floats(0.1, 3),
)
def test_moving_disc_check_agrees_with_dense_sampling(
    a: tuple[float, float],
    b: tuple[float, float],
    ta: float,
    dur: float,
    obstacle: list[tuple[float, float, float]],
    r: float,
) -> None:
    w = np.array(sorted(obstacle))
    world = CollisionWorld(radius=r, moving=[MovingDisc(1.0, Trajectory(w))], margin=0.0)
    p0, p1 = np.array(a), np.array(b)
    free = world.edge_free(p0, ta, p1, ta + dur)
    gap = _sampled_gap(p0, ta, p1, ta + dur, w)
    # Sampling can miss the closest instant by at most (relative speed) × (sample spacing).
    seg_speed = np.hypot(*np.diff(w[:, 1:], axis=0).T) / np.maximum(np.diff(w[:, 0]), 1e-9)
    speed = np.hypot(*(p1 - p0)) / dur + (seg_speed.max() if len(seg_speed) else 0.0)
    slack = speed * dur / 10000 + 1e-9
    if gap < 1.0 + r - slack:
        assert not free, f"sampled gap {gap} < {1.0 + r}"
    if gap > 1.0 + r + slack:
        assert free, f"sampled gap {gap} > {1.0 + r}"


@settings(max_examples=100, deadline=None)
@given(a=point, b=point, c=point, rc=st.floats(0.1, 3), r=st.floats(0.1, 3))
def test_static_disc_check_is_point_to_segment_distance(
    a: tuple[float, float], b: tuple[float, float], c: tuple[float, float], rc: float, r: float
) -> None:
    world = CollisionWorld(radius=r, static=[Disc(*c, rc)], margin=0.0)
    p0, p1, centre = np.array(a), np.array(b), np.array(c)
    ts = np.linspace(0, 1, 20001)[:, None]
    gap = np.min(np.hypot(*(p0 + ts * (p1 - p0) - centre).T))
    slack = np.hypot(*(p1 - p0)) / 20000 + 1e-9
    free = world.edge_free(p0, 0.0, p1, 10.0)
    if gap < r + rc - slack:
        assert not free
    if gap > r + rc + slack:
        assert free


def test_a_moving_obstacle_waits_at_its_first_waypoint_and_stays_at_its_last() -> None:
    mover = MovingDisc(1.0, Trajectory([[10, 0, 0], [20, 10, 0]]))
    world = CollisionWorld(radius=1.0, moving=[mover])
    here = np.array([0.0, 0.0])
    there = np.array([10.0, 0.0])
    assert not world.hold_free(here, 0.0, 5.0)  # before t = 10 it already stands at (0, 0)
    assert world.hold_free(here, 16.0, 100.0)  # it has left
    assert not world.hold_free(there, 1000.0, None)  # and it never leaves its last waypoint
    gone = CollisionWorld(radius=1.0, moving=[MovingDisc(1.0, mover.trajectory, True)])
    assert gone.hold_free(there, 20.5, None)  # unless it leaves the field on arrival


def test_head_on_robots_collide_between_waypoints_not_at_them() -> None:
    # Both are far apart at every waypoint time; they meet at t = 5 in the middle.
    oncoming = MovingDisc(1.0, Trajectory([[0, 10, 0], [10, 0, 0]]))
    world = CollisionWorld(radius=1.0, moving=[oncoming])
    assert not world.edge_free(np.array([0.0, 0.0]), 0.0, np.array([10.0, 0.0]), 10.0)
    # Passing 2.5 m to the side is fine; passing 1.9 m (less than 2 radii) is not.
    assert world.edge_free(np.array([0.0, 2.5]), 0.0, np.array([10.0, 2.5]), 10.0)
    assert not world.edge_free(np.array([0.0, 1.9]), 0.0, np.array([10.0, 1.9]), 10.0)


def test_a_batch_gives_the_same_answers_as_single_edges() -> None:
    rng = np.random.default_rng(7)
    static = [Disc(*rng.uniform(0, 30, 2), rng.uniform(0.5, 2)) for _ in range(8)]
    moving = [
        MovingDisc(
            1.0,
            Trajectory(
                np.column_stack([np.sort(rng.uniform(0, 60, 4)), rng.uniform(0, 30, (4, 2))])
            ),
        )
        for _ in range(6)
    ]
    world = CollisionWorld(radius=0.8, static=static, moving=moving)
    n = 80  # more than the pre-tiled batch size
    p0, p1 = rng.uniform(0, 30, (n, 2)), rng.uniform(0, 30, (n, 2))
    ta = rng.uniform(0, 50, n)
    tb = ta + rng.uniform(0, 30, n)
    batch = world.edges_free(p0, ta, p1, tb)
    single = [world.edge_free(p0[i], ta[i], p1[i], tb[i]) for i in range(n)]
    assert batch.tolist() == single
    assert 0 < batch.sum() < n  # the sample exercises both answers


# ------------------------------------------------------------------------------ FCL shapes


def _point_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    u = b - a
    uu = float(u @ u)
    s = 0.0 if uu < 1e-18 else float(np.clip((p - a) @ u / uu, 0, 1))
    return float(np.hypot(*(a + s * u - p)))


def _segments_cross(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> bool:
    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> float:
        return float((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))

    return orient(a, b, c) * orient(a, b, d) < 0 and orient(c, d, a) * orient(c, d, b) < 0


def _segment_polygon_gap(a: np.ndarray, b: np.ndarray, poly: np.ndarray) -> float:
    """Independent exact distance from segment ab to a convex polygon (0 when they meet)."""
    e = np.roll(poly, -1, axis=0) - poly
    cross = e[:, 0] * (a[1] - poly[:, 1]) - e[:, 1] * (a[0] - poly[:, 0])
    if np.all(cross >= 0) or np.all(cross <= 0):
        return 0.0  # a is inside
    best = np.inf
    for p, q in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        if _segments_cross(a, b, p, q):
            return 0.0
        d = min(_point_segment(a, p, q), _point_segment(b, p, q))
        best = min(best, d, _point_segment(p, a, b), _point_segment(q, a, b))
    return best


@settings(max_examples=150, deadline=None)
@given(
    a=point,
    b=point,
    box=st.tuples(coord, coord, st.floats(0.5, 6), st.floats(0.5, 6), st.floats(0, 180)),
    r=st.floats(0.2, 2),
)
def test_box_check_agrees_with_geometry(
    a: tuple[float, float],
    b: tuple[float, float],
    box: tuple[float, float, float, float, float],
    r: float,
) -> None:
    shape = BoxObstacle(*box)
    world = CollisionWorld(radius=r, shapes=[shape], margin=0.0)
    gap = _segment_polygon_gap(np.array(a), np.array(b), shape.corners())
    free = world.edge_free(np.array(a), 0.0, np.array(b), 1.0)
    slack = 1e-6  # both sides are exact
    if gap < r - slack:
        assert not free
    if gap > r + slack:
        assert free


def test_polygon_and_waiting_next_to_it() -> None:
    triangle = PolygonObstacle(((0.0, 0.0), (4.0, 0.0), (2.0, 3.0)))
    world = CollisionWorld(radius=1.0, shapes=[triangle])
    assert not world.hold_free(np.array([2.0, 1.0]), 0.0, 5.0)  # inside
    assert not world.hold_free(np.array([2.0, -0.9]), 0.0, 5.0)  # 0.9 m below an edge
    assert world.hold_free(np.array([2.0, -1.1]), 0.0, None)
    assert not world.edge_free(np.array([-5.0, 1.0]), 0.0, np.array([9.0, 1.0]), 30.0)
    with pytest.raises(ValueError, match="self-intersecting"):
        PolygonObstacle(((0, 0), (2, 2), (2, 0), (0, 2)))


def test_trajectory_collides_checks_from_since_and_after_arrival() -> None:
    traj = Trajectory([[0, 0, 0], [10, 5, 0]])
    early = MovingDisc(1.0, Trajectory([[0, 0, 0], [1, 0, 0], [2, -30, 0]]), True)
    assert trajectory_collides(traj, [], [early], 1.0)
    assert not trajectory_collides(traj, [], [early], 1.0, since=3.0)
    # An obstacle that reaches the robot's destination after the robot stopped there.
    late = MovingDisc(1.0, Trajectory([[20, 30, 0], [40, 5, 0]]))
    assert trajectory_collides(traj, [], [late], 1.0)
    assert not trajectory_collides(traj, [], [late], 1.0, hold_after_arrival=5.0)
    assert trajectory_collides(traj, [Disc(2.5, 1.2, 0.5)], [], 1.0)
    assert not trajectory_collides(traj, [Disc(2.5, 1.6, 0.5)], [], 1.0)
