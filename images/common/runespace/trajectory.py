"""Timed trajectories: waypoints ``[t, x, y]`` with straight, constant-speed motion between them.

This is the one representation the planner returns, the robots exchange (a higher-priority
robot's trajectory is a lower-priority robot's moving obstacle) and the results code reads.
Before its first waypoint an object stands at the first position, after its last at the last:
the planner and the collision checks rely on that convention.
"""

from __future__ import annotations

import bisect

import numpy as np
from numpy.typing import ArrayLike, NDArray


class Trajectory:
    """An immutable array of ``[t, x, y]`` waypoints with non-decreasing times."""

    __slots__ = ("_t", "_w", "_xy")

    def __init__(self, waypoints: ArrayLike) -> None:
        w = np.array(waypoints, dtype=float)
        if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < 1:
            raise ValueError("a trajectory needs at least one [t, x, y] waypoint")
        if not np.all(np.isfinite(w)):
            raise ValueError("trajectory waypoints must be finite numbers")
        if np.any(np.diff(w[:, 0]) < 0):
            raise ValueError("trajectory waypoint times must not decrease")
        w.setflags(write=False)
        self._w = w
        self._t: list[float] | None = None  # the times as floats, made when first needed
        self._xy: list[list[float]] = []  # the points as floats, made with _t

    @classmethod
    def stationary(cls, t: float, x: float, y: float) -> Trajectory:
        """An object that never moves (one waypoint)."""
        return cls([[t, x, y]])

    @property
    def waypoints(self) -> NDArray[np.float64]:
        """The ``(n, 3)`` read-only array of ``[t, x, y]``."""
        return self._w

    @property
    def times(self) -> NDArray[np.float64]:
        return self._w[:, 0]

    @property
    def points(self) -> NDArray[np.float64]:
        return self._w[:, 1:]

    @property
    def start_time(self) -> float:
        return float(self._w[0, 0])

    @property
    def end_time(self) -> float:
        return float(self._w[-1, 0])

    def __len__(self) -> int:
        return int(self._w.shape[0])

    def __repr__(self) -> str:
        return f"Trajectory({self._w.tolist()!r})"

    def position_at(self, t: float) -> NDArray[np.float64]:
        """Position ``[x, y]`` at time ``t`` (held at the ends); :meth:`positions_at` for
        many times at once."""
        return np.array(self.xy_at(t))

    def xy_at(self, t: float) -> tuple[float, float]:
        """:meth:`position_at` in plain floats, with no array made: robots ask this every step,
        where numpy's per-call cost on two-element arrays was most of the answer."""
        if self._t is None:
            self._t = self._w[:, 0].tolist()
            self._xy = self._w[:, 1:].tolist()
        times, xy = self._t, self._xy
        if t >= times[-1]:
            return tuple(xy[-1])  # type: ignore[return-value]
        i = bisect.bisect_right(times, t) - 1  # at a repeated time the later segment wins
        if i < 0:
            return tuple(xy[0])  # type: ignore[return-value]
        f = (t - times[i]) / (times[i + 1] - times[i])  # times[i] <= t < times[i + 1]
        (x0, y0), (x1, y1) = xy[i], xy[i + 1]
        return (x0 * (1.0 - f) + x1 * f, y0 * (1.0 - f) + y1 * f)

    def positions_at(self, ts: ArrayLike) -> NDArray[np.float64]:
        """Positions ``(m, 2)`` at the times ``ts`` (held at the ends)."""
        ts = np.asarray(ts, dtype=float)
        times, pts = self.times, self.points
        if len(times) == 1:
            return np.broadcast_to(pts[0], (ts.size, 2)).copy()
        # Index of the segment that contains each time; at a repeated time the later wins.
        i = np.clip(np.searchsorted(times, ts, side="right") - 1, 0, len(times) - 2)
        t0, t1 = times[i], times[i + 1]
        span = t1 - t0
        with np.errstate(invalid="ignore", divide="ignore"):
            # a jump (span 0) is taken at its time, not before: ahead of a trajectory that
            # starts with one, the object still stands at the first waypoint
            f = np.where(span > 0, (ts - t0) / span, np.where(ts >= t1, 1.0, 0.0))
        f = np.clip(f, 0.0, 1.0)[:, None]
        return pts[i] * (1.0 - f) + pts[i + 1] * f

    def cut(self, t_from: float, t_to: float) -> Trajectory:
        """The part from ``t_from`` to ``t_to``, with the positions at both ends."""
        inside = self._w[(self._w[:, 0] > t_from) & (self._w[:, 0] < t_to)]
        return Trajectory([[t_from, *self.position_at(t_from)], *inside,
                           [t_to, *self.position_at(t_to)]])

    def segment_speeds(self) -> NDArray[np.float64]:
        """Speed of every segment (0 for an instantaneous, zero-length one)."""
        d = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        dt = np.diff(self.times)
        with np.errstate(invalid="ignore", divide="ignore"):
            v = np.where(dt > 0, d / np.where(dt > 0, dt, 1.0), np.where(d > 0, np.inf, 0.0))
        return v

    def to_list(self) -> list[list[float]]:
        return [[float(t), float(x), float(y)] for t, x, y in self._w]
