"""Trajectories and the one definition of waiting time and turns."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from runespace.metrics import (
    STATIONARY_EPS_M,
    TURN_THRESHOLD_DEG,
    path_length,
    turn_count,
    waiting_time,
)
from runespace.trajectory import Trajectory


def test_positions_are_linear_between_waypoints_and_held_at_the_ends() -> None:
    traj = Trajectory([[2, 0, 0], [4, 2, 0], [4, 5, 5], [8, 5, 9]])
    assert traj.position_at(0).tolist() == [0, 0]
    assert traj.position_at(3).tolist() == [1, 0]
    assert traj.position_at(4).tolist() == [5, 5]  # at a jump the later waypoint wins
    assert traj.position_at(6).tolist() == [5, 7]
    assert traj.position_at(100).tolist() == [5, 9]
    assert traj.positions_at([2, 8]).tolist() == [[0, 0], [5, 9]]
    assert Trajectory.stationary(1, 3, 4).position_at(-5).tolist() == [3, 4]


@given(st.lists(st.tuples(st.integers(0, 20), st.floats(-50, 50), st.floats(-50, 50)),
                min_size=1, max_size=8),
       st.lists(st.floats(-5, 30), min_size=1, max_size=10))
def test_position_at_one_time_agrees_with_positions_at(waypoints, times) -> None:
    traj = Trajectory(sorted(waypoints, key=lambda w: w[0]))  # repeated times included
    many = traj.positions_at(times)
    for t, expected in zip(times, many, strict=True):
        np.testing.assert_allclose(traj.position_at(t), expected, rtol=0, atol=1e-9)
        x, y = traj.xy_at(t)  # the plain-float form robots use every step
        assert type(x) is float and type(y) is float
        np.testing.assert_allclose((x, y), expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    ("waypoints", "message"),
    [([], "at least one"), ([[0, 0]], "at least one"), ([[1, 0, 0], [0, 1, 1]], "decrease")],
)
def test_malformed_trajectories_are_refused(waypoints: list, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Trajectory(waypoints)


def test_waypoints_are_read_only() -> None:
    traj = Trajectory([[0, 0, 0], [1, 1, 1]])
    with pytest.raises(ValueError):
        traj.waypoints[0, 0] = 5


def test_waiting_time_counts_only_time_spent_in_place() -> None:
    traj = Trajectory([[0, 0, 0], [5, 0, 0], [7, 1, 0], [7, 1, 0], [10, 1, 0], [12, 1, 1e-9]])
    # 5 s at the start, 3 s later; a 1e-9 m creep is still standing (below STATIONARY_EPS_M).
    assert STATIONARY_EPS_M > 1e-9
    assert waiting_time(traj) == pytest.approx(10.0)
    assert waiting_time(Trajectory([[0, 0, 0], [4, 2, 0]])) == 0.0


def test_a_turn_is_a_heading_change_above_the_threshold_between_moving_segments() -> None:
    right = np.radians(TURN_THRESHOLD_DEG + 1)
    slight = np.radians(TURN_THRESHOLD_DEG - 1)
    w = [
        [0, 0, 0],
        [1, 1, 0],
        [2, 1, 0],  # waiting does not break the straight line: no turn here
        [3, 2, 0],
        [4, 2 + np.cos(slight), np.sin(slight)],  # below the threshold: not a turn
        [5, 2 + np.cos(slight) + np.cos(right + slight), np.sin(slight) + np.sin(right + slight)],
        [6, 0, 5],  # a sharp turn
    ]
    assert turn_count(Trajectory(w)) == 2
    assert turn_count(Trajectory(w), threshold_deg=0.5) == 3
    assert turn_count(Trajectory([[0, 0, 0], [1, 1, 0]])) == 0


def test_path_length_sums_the_segments() -> None:
    assert path_length(Trajectory([[0, 0, 0], [1, 3, 4], [2, 3, 4], [3, 3, 0]])) == 9.0


def test_cut_keeps_the_waypoints_inside_and_interpolates_the_ends():
    traj = Trajectory([[0.0, 0.0, 0.0], [10.0, 10.0, 0.0], [20.0, 10.0, 10.0]])
    part = traj.cut(5.0, 15.0)
    assert part.to_list() == [[5.0, 5.0, 0.0], [10.0, 10.0, 0.0], [15.0, 10.0, 5.0]]
    assert traj.cut(25.0, 30.0).to_list() == [[25.0, 10.0, 10.0], [30.0, 10.0, 10.0]]
