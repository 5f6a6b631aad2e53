"""Ground truth of the emulated world: where every body is, what each robot senses, what touched.

The Map Manager is the only place that knows where things really are (thesis section 4.2). Every
robot reports a timed trajectory ``[[t, x, y], ...]`` (:mod:`runespace.messages`); the world moves
each robot along its latest trajectory but never faster than the robot's maximum velocity, so a
robot cannot cheat by reporting an impossible plan. A robot without a trajectory stands still.

Per step it answers three questions, vectorised over all robots at once (scenario 5 has 100
robots and 40 obstacles every 250 ms on two cores):

* *visual sensor* (Table 6.3): which obstacles a robot sees for the first time, i.e. the gap
  from its centre to the obstacle's boundary is at most the visual range (10 m). A robot is told
  about an obstacle once, as in section 6.1.2 ("at first time they are close enough").
* *WLAN card*: which neighbours appear or disappear, from the master's ``connected`` pairs. The
  world runs no channel model of its own: "connected" has one definition
  (:func:`channel.connected`), evaluated by the master from the ΔQ the shaper applies. Robot a's
  neighbours are the robots its radio reaches: b with (a, b) connected.
* *collisions*: any robot and any other body (robot or obstacle) closer than the sum of their
  radii at any instant of the step; within a step every body moves linearly, so the closest
  approach is exact, not sampled. A collision is counted once when it begins. Obstacles touching
  each other are scenery, not collisions.

On arrival a robot leaves the field (``on_arrival: leave``, as if docked) or stays put (``stay``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
ARRIVE_EPS_M = 1e-3  # a robot this close to its destination has arrived
_SPEED_SLACK = 1e-9  # relative: a trajectory exactly at vmax is not clipped by rounding
MAX_OBSTACLE_WAYPOINTS = 200


class ObstacleMotion:
    """An obstacle visiting waypoints at constant speed; with ``loop`` it returns and repeats."""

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


@dataclass
class Obstacles:
    ids: list[str]
    radius: Array  # (m,)
    start: Array  # (m, 2)
    motions: dict[int, ObstacleMotion] = field(default_factory=dict)

    def positions_at(self, t: float) -> Array:
        pos = self.start.copy()
        for j, motion in self.motions.items():
            pos[j] = motion.position_at(t)
        return pos

    def trajectory(self, j: int, t: float, horizon_s: float) -> list[list[float]]:
        if j in self.motions:
            return self.motions[j].trajectory_from(t, horizon_s)
        return [[t, float(self.start[j, 0]), float(self.start[j, 1])]]

    @classmethod
    def from_scenario(cls, obstacles: list[dict]) -> Obstacles:
        motions = {}
        for j, o in enumerate(obstacles):
            m = o.get("motion")
            if m:
                motions[j] = ObstacleMotion(np.asarray(o["position"], float),
                                            np.asarray(m["waypoints"], float).reshape(-1, 2),
                                            float(m["speed"]), bool(m["loop"]))
        return cls(ids=[o["id"] for o in obstacles],
                   radius=np.array([o["shape"]["radius"] for o in obstacles], dtype=float),
                   start=np.array([o["position"] for o in obstacles], dtype=float).reshape(-1, 2),
                   motions=motions)


@dataclass(frozen=True)
class Sighting:
    robot: int
    obstacle: int
    distance: float  # centre to centre, m
    gap: float  # robot centre to obstacle boundary, m


@dataclass(frozen=True)
class Collision:
    a: str
    b: str
    distance: float  # closest approach of the centres in the step, m
    reach: float  # sum of radii, m


@dataclass
class World:
    ids: list[str]
    position: Array  # (n, 2) m
    destination: Array  # (n, 2) m
    vmax: Array  # (n,) m/s
    radius: Array  # (n,) m
    obstacles: Obstacles
    visual_range: float = 10.0
    leave_on_arrival: bool = True
    arrived: NDArray[np.bool_] = field(init=False)
    velocity: Array = field(init=False)
    seen: NDArray[np.bool_] = field(init=False)  # (n, m): robot was told of obstacle
    neighbours: NDArray[np.bool_] = field(init=False)  # (n, n): b is a's neighbour
    collisions: int = field(init=False, default=0)
    _touching: set[tuple[str, str]] = field(init=False, default_factory=set)
    _traj: Array = field(init=False)  # (n, W, 3) padded with t = +inf
    _count: NDArray[np.int64] = field(init=False)  # waypoints per robot (0: none)

    def __post_init__(self) -> None:
        n, m = len(self.ids), len(self.obstacles.ids)
        self.index = {r: i for i, r in enumerate(self.ids)}
        self.arrived = np.zeros(n, dtype=bool)
        self.velocity = np.zeros_like(self.position)
        self.seen = np.zeros((n, m), dtype=bool)
        self.neighbours = np.zeros((n, n), dtype=bool)
        self._traj = np.full((n, 4, 3), np.inf)
        self._count = np.zeros(n, dtype=np.int64)

    @classmethod
    def from_scenario(cls, scenario: dict) -> World:
        robots = scenario["robots"]
        return cls(ids=[r["id"] for r in robots],
                   position=np.array([r["source"] for r in robots], dtype=float),
                   destination=np.array([r["destination"] for r in robots], dtype=float),
                   vmax=np.array([r["max_velocity"] for r in robots], dtype=float),
                   radius=np.array([r["radius"] for r in robots], dtype=float),
                   obstacles=Obstacles.from_scenario(scenario.get("obstacles", [])),
                   visual_range=float(scenario.get("sensors", {}).get("visual_range", 10.0)),
                   leave_on_arrival=scenario.get("on_arrival", "leave") == "leave")

    # -- trajectories -----------------------------------------------------------------------
    def set_trajectory(self, robot: int, waypoints: Array) -> None:
        """The robot's newest trajectory (validated ``(k, 3)`` array of ``[t, x, y]``)."""
        w = np.asarray(waypoints, dtype=float).reshape(-1, 3)
        if len(w) > self._traj.shape[1]:
            grown = np.full((len(self.ids), max(len(w), 2 * self._traj.shape[1]), 3), np.inf)
            grown[:, : self._traj.shape[1]] = self._traj
            self._traj = grown
        self._traj[robot] = np.inf
        self._traj[robot, : len(w)] = w
        self._count[robot] = len(w)

    def trajectory(self, robot: int) -> list[list[float]] | None:
        c = int(self._count[robot])
        return self._traj[robot, :c].tolist() if c else None

    def targets(self, t: float) -> Array:
        """Where each robot's trajectory puts it at ``t`` (held at the ends; none: where it is)."""
        out = self.position.copy()
        has = np.flatnonzero(self._count > 0)
        if len(has) == 0:
            return out
        w, c = self._traj[has], self._count[has]
        rows = np.arange(len(has))
        i = (w[:, :, 0] <= t).sum(axis=1) - 1
        j = np.clip(i, 0, c - 1)
        k = np.minimum(j + 1, c - 1)
        t0, t1 = w[rows, j, 0], w[rows, k, 0]
        span = t1 - t0
        f = np.clip(np.divide(t - t0, span, out=np.ones_like(span), where=span > 0), 0.0, 1.0)
        p = w[rows, j, 1:] + (w[rows, k, 1:] - w[rows, j, 1:]) * f[:, None]
        p[i < 0] = w[rows[i < 0], 0, 1:]
        out[has] = p
        return out

    # -- the step ---------------------------------------------------------------------------
    @property
    def present(self) -> NDArray[np.bool_]:
        """Robots in the field (an arrived robot that left is not)."""
        return ~(self.arrived & self.leave_on_arrival)

    def advance(self, t_from: float, t_to: float) -> tuple[list[Collision], list[int]]:
        """Move every robot from ``t_from`` to ``t_to``; the collisions begun and the arrivals."""
        dt = t_to - t_from
        old = self.position
        in_field = self.present
        moving = in_field & ~self.arrived
        step = self.targets(t_to) - old
        dist = np.linalg.norm(step, axis=1)
        cap = self.vmax * dt * (1.0 + _SPEED_SLACK)
        scale = np.divide(cap, dist, out=np.ones_like(dist), where=dist > cap)
        new = np.where(moving[:, None], old + step * scale[:, None], old)
        self.velocity = (new - old) / dt if dt > 0 else np.zeros_like(old)
        collisions = self._collisions(old, new, in_field, t_from, t_to)
        self.position = new
        now = moving & (np.linalg.norm(new - self.destination, axis=1) < ARRIVE_EPS_M)
        self.arrived |= now
        return collisions, np.flatnonzero(now).tolist()

    def sense_obstacles(self, t: float) -> list[Sighting]:
        """Obstacles that come into a robot's visual range for the first time at ``t``."""
        if len(self.obstacles.ids) == 0:
            return []
        centres = self.obstacles.positions_at(t)
        d = np.linalg.norm(self.position[:, None, :] - centres[None, :, :], axis=2)
        gap = d - self.obstacles.radius[None, :]
        new = (gap <= self.visual_range) & ~self.seen & self.present[:, None]
        self.seen |= new
        return [Sighting(int(r), int(o), float(d[r, o]), float(gap[r, o]))
                for r, o in zip(*np.nonzero(new), strict=True)]

    def neighbourhood(self, connected: list[tuple[str, str]] | None
                      ) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
        """(appeared, disappeared) ordered pairs (robot, neighbour) from the connected pairs."""
        now = np.zeros_like(self.neighbours)
        ij = self._pair_indices(connected or [])
        if len(ij):
            now[ij[:, 0], ij[:, 1]] = True
        present = self.present
        now &= present[:, None] & present[None, :]
        np.fill_diagonal(now, False)
        appeared = list(zip(*np.nonzero(now & ~self.neighbours), strict=True))
        gone = list(zip(*np.nonzero(self.neighbours & ~now), strict=True))
        self.neighbours = now
        return ([(int(a), int(b)) for a, b in appeared], [(int(a), int(b)) for a, b in gone])

    def _pair_indices(self, pairs: list[tuple[str, str]]) -> NDArray[np.int64]:
        """(k, 2) robot indices of named pairs; the map runs in C (thousands of pairs a step)."""
        try:
            flat = np.fromiter(map(self.index.__getitem__, itertools.chain.from_iterable(pairs)),
                               dtype=np.int64, count=2 * len(pairs))
            return flat.reshape(-1, 2)
        except (KeyError, ValueError):  # a name that is not a robot (or a malformed pair)
            known = [(self.index[a], self.index[b]) for a, b in pairs
                     if a in self.index and b in self.index]
            return np.array(known, dtype=np.int64).reshape(-1, 2)

    def present_positions(self) -> dict[str, tuple[float, float]]:
        return {i: (float(p[0]), float(p[1])) for i, p, here in
                zip(self.ids, self.position, self.present, strict=True) if here}

    def present_velocities(self) -> dict[str, tuple[float, float]]:
        return {i: (float(v[0]), float(v[1])) for i, v, here in
                zip(self.ids, self.velocity, self.present, strict=True) if here}

    def arrived_ids(self) -> list[str]:
        return [i for i, a in zip(self.ids, self.arrived, strict=True) if a]

    # -- collisions -------------------------------------------------------------------------
    def _collisions(self, old: Array, new: Array, in_field: NDArray[np.bool_], t_from: float,
                    t_to: float) -> list[Collision]:
        obs = self.obstacles
        touching: dict[tuple[str, str], Collision] = {}
        d_rr = closest_approach(old, new, old, new)
        reach_rr = self.radius[:, None] + self.radius[None, :]
        hit = (d_rr < reach_rr) & np.triu(np.ones_like(d_rr, dtype=bool), 1)
        hit &= in_field[:, None] & in_field[None, :]
        for a, b in zip(*np.nonzero(hit), strict=True):
            touching[(self.ids[a], self.ids[b])] = Collision(
                self.ids[a], self.ids[b], float(d_rr[a, b]), float(reach_rr[a, b]))
        if len(obs.ids):
            d_ro = closest_approach(old, new, obs.positions_at(t_from), obs.positions_at(t_to))
            reach_ro = self.radius[:, None] + obs.radius[None, :]
            for a, o in zip(*np.nonzero((d_ro < reach_ro) & in_field[:, None]), strict=True):
                touching[(self.ids[a], obs.ids[o])] = Collision(
                    self.ids[a], obs.ids[o], float(d_ro[a, o]), float(reach_ro[a, o]))
        begun = [c for pair, c in touching.items() if pair not in self._touching]
        self._touching = set(touching)
        self.collisions += len(begun)
        return begun


def closest_approach(a0: Array, a1: Array, b0: Array, b1: Array) -> Array:
    """(len(a), len(b)) least centre distance while every body moves linearly from 0 to 1."""
    rel = a0[:, None, :] - b0[None, :, :]
    drel = (a1 - a0)[:, None, :] - (b1 - b0)[None, :, :]
    dd = np.einsum("ijk,ijk->ij", drel, drel)
    s = np.clip(np.divide(-np.einsum("ijk,ijk->ij", rel, drel), dd, out=np.zeros_like(dd),
                          where=dd > 0), 0.0, 1.0)
    return np.linalg.norm(rel + s[:, :, None] * drel, axis=2)
