"""Waiting time and turns of a trajectory: the two path measures of the thesis' Figures 7.2/7.3.

They are defined here, once, so that the planner's tests, the benchmark and the results code that
draws the figures count the same thing:

* a segment is **stationary** when the robot moves less than ``STATIONARY_EPS_M`` metres along
  it; **waiting time** is the total duration of stationary segments (time spent in place,
  including the wait of a planned "stay here" edge, but not the instant of arrival);
* a **turn** is a heading change of more than ``TURN_THRESHOLD_DEG`` degrees between two
  consecutive *moving* segments (stationary segments between them are skipped, so stopping and
  going on in the same direction is not a turn, and going on in another direction is one).
"""

from __future__ import annotations

import numpy as np

from runespace.trajectory import Trajectory

#: Heading change (degrees) above which two consecutive moving segments count as one turn.
TURN_THRESHOLD_DEG = 10.0
#: A segment shorter than this (metres) is the robot standing still.
STATIONARY_EPS_M = 1e-6


def _segments(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    delta = np.diff(traj.points, axis=0)
    return delta, np.diff(traj.times)


def waiting_time(traj: Trajectory, eps_m: float = STATIONARY_EPS_M) -> float:
    """Seconds spent stationary (segments shorter than ``eps_m`` with positive duration)."""
    delta, dt = _segments(traj)
    still = np.linalg.norm(delta, axis=1) < eps_m
    return float(np.sum(dt[still]))


def turn_count(
    traj: Trajectory,
    threshold_deg: float = TURN_THRESHOLD_DEG,
    eps_m: float = STATIONARY_EPS_M,
) -> int:
    """Number of heading changes larger than ``threshold_deg`` between moving segments."""
    delta, _ = _segments(traj)
    moving = delta[np.linalg.norm(delta, axis=1) >= eps_m]
    if len(moving) < 2:
        return 0
    heading = np.arctan2(moving[:, 1], moving[:, 0])
    change = np.abs(np.angle(np.exp(1j * np.diff(heading))))
    return int(np.sum(change > np.radians(threshold_deg)))


def path_length(traj: Trajectory) -> float:
    """Distance travelled (metres)."""
    delta, _ = _segments(traj)
    return float(np.sum(np.linalg.norm(delta, axis=1)))
