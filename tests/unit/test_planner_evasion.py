"""Where a robot that found no path waits: in place if that stays clear, else a step aside that
an independent, sampled check finds clear of the robot coming through and of the walls."""

from __future__ import annotations

import numpy as np

from robot.planner import BoxObstacle, CollisionWorld, Disc, MovingDisc
from robot.planner.evasion import STAND_CLEAR_S, waiting_place
from runespace.trajectory import Trajectory

R = 1.0
VMAX = 0.5
#: A higher-priority robot that drives along y = 0 through (0, 0) at t = 6 and leaves at x -30.
THROUGH = MovingDisc(R, Trajectory([[0.0, 3.0, 0.0], [66.0, -30.0, 0.0]]), leaves_on_arrival=True)


def _closest_approach(ours: Trajectory, theirs: MovingDisc, until: float) -> float:
    """Sampled (every 10 ms), for the check to be independent of the closed form it tests."""
    ts = np.arange(ours.start_time, until, 0.01)
    gone = ts > theirs.trajectory.end_time if theirs.leaves_on_arrival else np.zeros_like(ts, bool)
    gaps = np.linalg.norm(ours.positions_at(ts) - theirs.trajectory.positions_at(ts), axis=1)
    return float(np.min(np.where(gone, np.inf, gaps)))


def test_a_robot_in_nobodys_way_waits_where_it_stands():
    world = CollisionWorld(R, static=[Disc(5.0, 5.0, 1.0)], moving=[THROUGH])
    wait = waiting_place(world, (0.0, 8.0), 0.0, VMAX, (20.0, 8.0))
    assert wait.how == "in place" and not wait.moved
    assert wait.trajectory.to_list() == [[0.0, 0.0, 8.0]]


def test_a_robot_on_a_higher_priority_path_steps_aside_and_stays_clear():
    world = CollisionWorld(R, moving=[THROUGH])
    assert not world.hold_free(np.array([0.0, 0.0]), 0.0, STAND_CLEAR_S), "the premise"
    wait = waiting_place(world, (0.0, 0.0), 0.0, VMAX, (-20.0, 0.0))
    assert wait.how == "a step aside" and wait.moved
    assert _closest_approach(wait.trajectory, THROUGH, 60.0) > 2 * R
    (t0, *p0), (t1, *p1) = wait.trajectory.to_list()
    assert (t0, p0) == (0.0, [0.0, 0.0])
    assert np.hypot(*np.subtract(p1, p0)) / (t1 - t0) <= VMAX + 1e-9, "no faster than it can"


def test_a_step_aside_does_not_go_through_a_wall():
    # the office's corridor: 6 m between the walls, so with a robot 2 m wide driving down it no
    # place is clear for good; the step aside is clear for as long as it was chosen to be
    walls = [BoxObstacle(0.0, 3.1, 40.0, 0.2, 0.0), BoxObstacle(0.0, -3.1, 40.0, 0.2, 0.0)]
    world = CollisionWorld(R, moving=[THROUGH], shapes=walls)
    wait = waiting_place(world, (0.0, 0.5), 0.0, VMAX, (-20.0, 0.0))
    assert wait.how == "a step aside"
    there = wait.trajectory.end_time
    assert _closest_approach(wait.trajectory, THROUGH, there + STAND_CLEAR_S) > 2 * R
    assert CollisionWorld(R, shapes=walls).static_edges_free(
        wait.trajectory.points[:1], wait.trajectory.points[1:])[0]


def test_nowhere_clear_means_standing_still_and_saying_so():
    # boxed in (0.2 m to spare on every side), with a higher-priority robot there in 6 s
    box = [BoxObstacle(0.0, 1.3, 3.0, 0.2, 0.0), BoxObstacle(0.0, -1.3, 3.0, 0.2, 0.0),
           BoxObstacle(1.3, 0.0, 0.2, 3.0, 0.0), BoxObstacle(-1.3, 0.0, 0.2, 3.0, 0.0)]
    soon = MovingDisc(R, Trajectory([[0.0, 3.0, 0.0], [66.0, -30.0, 0.0]]))
    world = CollisionWorld(R, moving=[soon], shapes=box)
    assert world.points_free(np.zeros((1, 2)), np.zeros(1))[0], "the premise: clear now"
    wait = waiting_place(world, (0.0, 0.0), 0.0, VMAX, (10.0, 0.0))
    assert wait.how == "in place, nowhere clear" and not wait.moved
    assert wait.trajectory.to_list() == [[0.0, 0.0, 0.0]]


def test_a_robot_that_learnt_of_a_wall_ahead_goes_on_as_far_as_it_safely_can():
    # it drives east along y = 0; a wall across its way at x = 12 is news, and a higher-priority
    # robot comes down x = 0 through where it stands now
    ours = Trajectory([[0.0, 0.0, 0.0], [40.0, 20.0, 0.0]])
    wall = BoxObstacle(12.0, 0.0, 0.2, 10.0, 0.0)
    down = MovingDisc(R, Trajectory([[0.0, 0.0, 3.0], [66.0, 0.0, -30.0]]), leaves_on_arrival=True)
    world = CollisionWorld(R, moving=[down], shapes=[wall])
    position = (1.0, 0.0)
    wait = waiting_place(world, position, 2.0, VMAX, (20.0, 0.0), current=ours)
    assert wait.how == "along its trajectory"
    assert np.allclose(wait.trajectory.points[:, 1], 0.0), "it stays on its trajectory"
    assert 10.0 <= wait.trajectory.points[-1, 0] < 12.0 - 0.1 - R, "as far as it can"
    assert _closest_approach(wait.trajectory, down, 80.0) > 2 * R
    assert CollisionWorld(R, shapes=[wall]).hold_free(wait.trajectory.points[-1], 0.0, None)
