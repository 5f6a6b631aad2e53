"""Obstacles that move: a disc visiting waypoints at constant speed, looping or not; and the
trajectory through waypoints with speeds a free-running robot is given or steers itself along.

Where a moving obstacle is at any instant is one idea, used by the Map Manager (the ground truth
it senses and collides with) and by offline planning (the route every robot plans round).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from runespace.scenario import Obstacle

Array = NDArray[np.float64]

MAX_OBSTACLE_WAYPOINTS = 200


def through_waypoints(start: tuple[float, float], points: Sequence[Sequence[float]],
                      speed: float | None, t0: float = 0.0, start_s: float = 0.0,
                      ) -> list[tuple[float, float, float]]:
    """``[t, x, y]`` from ``start`` at ``t0``, setting off at ``t0 + start_s``, through
    ``points`` (``[x, y]`` at ``speed``, or ``[x, y, speed]``); ValueError names a point
    with no speed."""
    out = [(t0, *start)]
    t, here = t0 + start_s, start
    if start_s > 0:
        out.append((t, *start))
    for i, p in enumerate(points):
        v = p[2] if len(p) > 2 else speed
        if v is None or not v > 0:
            raise ValueError(f"waypoints[{i}] has no speed (give [x, y, speed], or speed)")
        there = (float(p[0]), float(p[1]))
        t += math.dist(here, there) / v
        out.append((t, *there))
        here = there
    return out


class ObstacleMotion:
    """An obstacle visiting waypoints at constant speed; with ``loop`` it returns and repeats."""

    @classmethod
    def of(cls, obstacle: Obstacle) -> ObstacleMotion:
        """The motion of a scenario's moving obstacle (``obstacle.motion`` must be set)."""
        m = obstacle.motion
        if m is None:
            raise ValueError(f"obstacle {obstacle.id} does not move")
        return cls(np.asarray(obstacle.position, float),
                   np.asarray(m.waypoints, float).reshape(-1, 2), m.speed, m.loop)

    def __init__(self, start: Array, waypoints: Array, speed: float, loop: bool) -> None:
        pts = np.vstack([start, waypoints] + ([start] if loop else []))
        lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        self.points = pts
        self.times = np.concatenate([[0.0], np.cumsum(lengths / speed)])
        self.loop = loop and self.times[-1] > 0

    @property
    def period(self) -> float:
        return float(self.times[-1])

    def position_at(self, t: float) -> Array:
        tau = t % self.period if self.loop else min(t, self.period)
        return np.array([np.interp(tau, self.times, self.points[:, 0]),
                         np.interp(tau, self.times, self.points[:, 1])])

    def turns_between(self, t_from: float, t_to: float) -> list[float]:
        """Times strictly between ``t_from`` and ``t_to`` at which the obstacle turns."""
        if self.period <= 0:
            return []
        if not self.loop:
            return [float(tv) for tv in self.times[1:-1] if t_from < tv < t_to]
        out = []
        first = np.floor(t_from / self.period) * self.period
        for c in itertools.count():
            for tv in self.times[:-1]:
                at = float(first + c * self.period + tv)
                if at >= t_to:
                    return out
                if at > t_from:
                    out.append(at)
        return out  # pragma: no cover - the loop returns

    def trajectory_from(self, t: float, horizon_s: float) -> list[list[float]]:
        """Timed waypoints from ``t`` on, for ``horizon_s`` seconds (looping unrolled)."""
        out = [[t, *self.position_at(t).tolist()]]
        cycle0 = np.floor(t / self.period) * self.period if self.loop else 0.0
        for c in itertools.count():
            for tv, p in zip(self.times[1:], self.points[1:], strict=True):
                at = cycle0 + c * self.period + tv
                if at > t:
                    out.append([float(at), float(p[0]), float(p[1])])
                if at > t + horizon_s or len(out) >= MAX_OBSTACLE_WAYPOINTS:
                    return out
            if not self.loop:
                return out
        return out  # pragma: no cover - the loop returns
