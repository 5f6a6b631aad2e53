"""Where a robot waits when the planner finds no path.

The thesis' robots "wait constant time and keep on re-planning". Standing where it is is safe
among static obstacles, but not in the way of a higher-priority robot: that robot plans round no
one of lower priority, so it drives through a robot waiting on its path. (The office showed it:
rb10 learnt of a wall, turned back along the corridor, and ran into rb05, which had failed to
plan round rb10's new path a step before and stood still.)

So the waiting place is chosen: where the robot stands if it stays clear there for
:data:`STAND_CLEAR_S` (long enough to re-plan, and to step aside then). Otherwise a place that
stays clear for good (or, failing that, for :data:`STAND_CLEAR_S`), reached safely, in this
order: the farthest stop along the trajectory the robot follows now, up to its first conflict
(the usual case: it just learnt of a wall ahead, and standing still would leave it in the
corridor), then the nearest spot reached in a straight line at top speed. Only when no place is
clear does the robot stand still.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.planner.collision import CollisionWorld
from runespace.trajectory import Trajectory

#: How long a waiting place must stay clear after the robot got there (s).
STAND_CLEAR_S = 4.0
#: Steps aside that are tried: every direction (toward the destination first) at each distance.
DIRECTIONS = 16
DISTANCES_M = (0.5, 1.0, 2.0, 3.0, 4.0)
#: Stops along the current trajectory: one every STOP_EVERY_S, up to AHEAD_S ahead.
STOP_EVERY_S = 0.5
AHEAD_S = 20.0


@dataclass(frozen=True)
class Wait:
    trajectory: Trajectory
    how: str  # "in place", "along its trajectory", "a step aside" or "in place, nowhere clear"

    @property
    def moved(self) -> bool:
        return len(self.trajectory) > 1


def waiting_place(world: CollisionWorld, position: tuple[float, float], t: float, vmax: float,
                  destination: tuple[float, float], current: Trajectory | None = None) -> Wait:
    """Stand here, or go on to a stop of ``current``, or step aside from what ``world`` holds;
    see the module's docstring."""
    p = np.asarray(position, dtype=float)
    here = Trajectory.stationary(t, *position)
    if world.hold_free(p, t, t + STAND_CLEAR_S):
        return Wait(here, "in place")
    on_it = current is not None and np.allclose(current.position_at(t), p, atol=1e-3)
    along = _stops_along(world, current, t) if on_it else []
    ends, arrivals = _steps_aside(p, t, vmax, destination)
    free = np.flatnonzero(world.edges_free(np.broadcast_to(p, ends.shape), np.full(len(ends), t),
                                           ends, arrivals))
    aside = [Trajectory([[t, *position], [arrivals[i], *ends[i]]]) for i in free]
    candidates = [(c, "along its trajectory") for c in along] + [(c, "a step aside") for c in aside]
    for hold in (None, STAND_CLEAR_S):  # clear for good first
        for trajectory, how in candidates:
            t_end, end = trajectory.end_time, trajectory.points[-1]
            if world.hold_free(end, t_end, None if hold is None else t_end + hold):
                return Wait(trajectory, how)
    return Wait(here, "in place, nowhere clear")


def _stops_along(world: CollisionWorld, current: Trajectory, t: float) -> list[Trajectory]:
    """``current`` from ``t`` cut at each stop that the robot reaches without a conflict,
    farthest first."""
    end = min(current.end_time, t + AHEAD_S)
    stops = t + STOP_EVERY_S * np.arange(1, int((end - t) / STOP_EVERY_S) + 1)
    if len(stops) == 0:
        return []
    # the way ahead in pieces no longer than STOP_EVERY_S: free up to the first that is not
    times = np.union1d(current.cut(t, float(stops[-1])).times, stops)
    points = current.positions_at(times)
    free = world.edges_free(points[:-1], times[:-1], points[1:], times[1:])
    conflict = np.flatnonzero(~free)
    reached = times[conflict[0]] if len(conflict) else times[-1]
    return [current.cut(t, float(stop)) for stop in stops[::-1] if stop <= reached]


def _steps_aside(p: np.ndarray, t: float, vmax: float, destination: tuple[float, float]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Candidate spots, nearest first and, at one distance, closest in heading to the
    destination first; with the time the robot gets there."""
    goal = np.subtract(destination, p)
    heading = float(np.arctan2(goal[1], goal[0])) if np.any(goal) else 0.0
    turns = np.arange(DIRECTIONS) * (2 * np.pi / DIRECTIONS)
    turns = np.where(turns > np.pi, turns - 2 * np.pi, turns)
    angles = heading + turns[np.argsort(np.abs(turns), kind="stable")]
    d = np.repeat(DISTANCES_M, DIRECTIONS)
    a = np.tile(angles, len(DISTANCES_M))
    ends = p + d[:, None] * np.column_stack([np.cos(a), np.sin(a)])
    return ends, t + d / vmax
