"""Ground truth of the emulated world: where every body is, what each robot senses, what touched.

The Map Manager is the only place that knows where things really are (thesis section 4.2). Every
robot reports a timed trajectory ``[[t, x, y], ...]`` (:mod:`runespace.messages`); the world moves
each robot along its latest trajectory — through its waypoints, not cutting corners between step
instants — but never faster than the robot's maximum velocity (a trajectory that asks for more is
followed on the straight line to its point at the step's end, capped), so a robot cannot cheat by
reporting an impossible plan. A robot without a trajectory stands still.

Bodies have shapes (:mod:`runespace.shapes`): robots are discs; obstacles are discs (which may
move) or static boxes and polygons (walls, desks, pillars). python-fcl does the geometry where
shapes meet. Per step the world answers three questions for all robots at once (scenario 5 has
100 robots and 40 obstacles every 250 ms on two cores):

* *visual sensor* (Table 6.3): which obstacles a robot sees for the first time, i.e. the gap
  from its centre to the *nearest point* of the obstacle is at most the visual range (10 m) —
  for a wall, its nearest point, not its centre. A robot is told about an obstacle once, as in
  section 6.1.2 ("at first time they are close enough"). Shapes go through FCL's broad phase
  (a sphere of the visual range around each robot against the shapes' tree); discs may keep
  the closed form (``exact_circles``), which is tested to agree with FCL.
* *WLAN card*: which neighbours appear or disappear, from the master's ``connected`` pairs. The
  world runs no channel model of its own: "connected" has one definition
  (:func:`channel.connected`), evaluated by the master from the ΔQ the shaper applies. Robot a's
  neighbours are the robots its radio reaches: b appears the first step (a, b) is connected, and
  disappears once the pair has been down for ``neighbour_timeout_steps`` steps in a row (or at
  once when b leaves the field), as a WLAN card drops a station after an inactivity timeout.
  Without it, shadowing (σ dB drawn afresh every step) made pairs near the edge of range appear
  and disappear almost every step, and each time the robots forgot and re-learnt each other.
* *collisions*: any robot and any other body (robot or obstacle) closer than touching at any
  instant of the step. Broad phase: every body's swept volume over the step (a capsule per
  linear piece of its motion; a static shape's prisms) in FCL's ``DynamicAABBTreeCollisionManager``,
  so only pairs whose volumes touch are looked at, never all pairs. Narrow phase: a robot and a
  static shape touch when FCL says the robot's swept disc meets the shape (exact: the shape does
  not move); two discs touch when their closest approach, over the common time of their linear
  pieces, is below the sum of radii — in closed form (``exact_circles``), or through FCL on the
  relative motion. A collision is counted once when it begins. Obstacles touching each other are
  scenery, not collisions.

``fcl_queries`` holds the FCL calls of the last collision check and sensing (broad-phase queries
and narrow-phase calls). On arrival a robot leaves the field (``on_arrival: leave``, as if docked)
or stays put (``stay``). It leaves at the instant it reaches its destination, within the step, as
its neighbours plan round it (a ``leaves`` trajectory ends there), not at the step's end.

A robot out of the run (its space failed or was killed: :meth:`World.stop_robots`) *stops*: it
stays where it is, a body in the field (what runs into it, or what it is in the way of, is a
collision as any other), with its radio off (its pairs count as down, so it leaves its
neighbours' neighbourhoods through the timeout, and never appears again) and no sensing of its
own. The others see it as a static disc, once, when its nearest point comes within their visual
range (:meth:`World.sense_stopped`). It never arrives.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from runespace import shapes
from runespace.motion import ObstacleMotion
from runespace.scenario import Circle, Scenario
from runespace.scenario import Obstacle as ObstacleSpec
from runespace.shapes import FclPart, Scene

Array = NDArray[np.float64]
ARRIVE_EPS_M = 1e-3  # a robot this close to its destination has arrived
_SPEED_SLACK = 1e-9  # relative: a trajectory exactly at vmax is not clipped by rounding
_LENGTH_SLACK_M = 1e-9  # absolute, for the same reason
@dataclass
class Obstacles:
    """The obstacles: discs (``radius``, which may move) and static shapes (``bodies``).

    ``radius`` is a disc's radius, or the radius of a circle around a shape (its position is the
    shape's centre); ``bodies`` holds the :mod:`runespace.shapes` geometry of every obstacle that
    is not a disc.
    """

    ids: list[str]
    radius: Array  # (m,)
    start: Array  # (m, 2)
    motions: dict[int, ObstacleMotion] = field(default_factory=dict)
    bodies: dict[int, shapes.Shape] = field(default_factory=dict)

    def positions_at(self, t: float) -> Array:
        pos = self.start.copy()
        for j, motion in self.motions.items():
            pos[j] = motion.position_at(t)
        return pos

    def trajectory(self, j: int, t: float, horizon_s: float) -> list[list[float]]:
        if j in self.motions:
            return self.motions[j].trajectory_from(t, horizon_s)
        return [[t, float(self.start[j, 0]), float(self.start[j, 1])]]

    def shape_json(self, j: int) -> dict[str, Any] | None:
        """The shape of a non-disc obstacle, as messages carry it (None for a disc)."""
        body = self.bodies.get(j)
        return None if body is None else shapes.shape_to_json(body)

    @property
    def discs(self) -> NDArray[np.int64]:
        return np.array([j for j in range(len(self.ids)) if j not in self.bodies], dtype=np.int64)

    @classmethod
    def from_scenario(cls, obstacles: tuple[ObstacleSpec, ...]) -> Obstacles:
        motions, bodies = {}, {}
        radius = []
        for j, o in enumerate(obstacles):
            if isinstance(o.shape, Circle):
                radius.append(o.shape.radius)
            else:
                body = o.geometry()
                bodies[j] = body
                radius.append(shapes.bounding_circle(body)[1])
            if o.motion is not None:
                if j in bodies:
                    raise ValueError(f"obstacle {o.id}: only circles can move")
                motions[j] = ObstacleMotion.of(o)
        return cls(ids=[o.id for o in obstacles], radius=np.array(radius, dtype=float),
                   start=np.array([o.position for o in obstacles], dtype=float).reshape(-1, 2),
                   motions=motions, bodies=bodies)


@dataclass(frozen=True)
class Sighting:
    robot: int
    obstacle: int
    distance: float  # robot centre to obstacle centre, m
    gap: float  # robot centre to the obstacle's nearest point, m


@dataclass(frozen=True)
class StoppedSighting:
    """A stopped robot seen by another robot: indices into ``World.ids`` (not obstacles)."""

    robot: int  # the observer
    stopped: int  # the stopped robot
    distance: float  # centre to centre, m
    gap: float  # observer's centre to the stopped robot's nearest point, m


@dataclass(frozen=True)
class Collision:
    a: str
    b: str
    distance: float  # closest approach in the step: centre to centre, or centre to shape, m
    reach: float  # sum of radii (a disc), or the robot's radius (a shape), m


@dataclass(frozen=True)
class _Piece:
    """A body's linear motion from ``p0`` at ``t0`` to ``p1`` at ``t1`` within the step."""

    t0: float
    t1: float
    p0: Array
    p1: Array


def _polyline(t_from: float, t_to: float, start: Array, times: list[float],
              at: Any, end: Array) -> list[_Piece]:
    points = [start, *(at(t) for t in times), end]
    ts = [t_from, *times, t_to]
    return [_Piece(ta, tb, pa, pb) for ta, tb, pa, pb in
            zip(ts[:-1], ts[1:], points[:-1], points[1:], strict=True)]


def _approach(a: list[_Piece], b: list[_Piece]) -> float:
    """Least centre distance of two bodies moving along linear pieces (common times only)."""
    best = np.inf
    for pa, pb in itertools.product(a, b):
        lo, hi = max(pa.t0, pb.t0), min(pa.t1, pb.t1)
        if hi < lo:
            continue
        rel0 = _at(pa, lo) - _at(pb, lo)
        rel1 = _at(pa, hi) - _at(pb, hi)
        best = min(best, float(closest_approach(rel0[None], rel1[None], np.zeros((1, 2)),
                                                np.zeros((1, 2)))[0, 0]))
    return best


def _at(piece: _Piece, t: float) -> Array:
    span = piece.t1 - piece.t0
    f = 0.0 if span <= 0 else (t - piece.t0) / span
    return piece.p0 + (piece.p1 - piece.p0) * f


@dataclass
class World:
    ids: list[str]
    position: Array  # (n, 2) m
    destination: Array  # (n, 2) m
    vmax: Array  # (n,) m/s
    radius: Array  # (n,) m
    obstacles: Obstacles
    visual_range: float = 10.0
    neighbour_timeout_steps: int = 1  # steps a pair is down before its neighbour disappears
    leave_on_arrival: bool = True
    exact_circles: bool = True  # discs by closed form (else through FCL as well)
    #: (n,) free-running robots: moved along the trajectory they are given, never arriving
    free: NDArray[np.bool_] | None = None
    arrived: NDArray[np.bool_] = field(init=False)
    stopped: NDArray[np.bool_] = field(init=False)  # (n,): out of the run, standing still
    velocity: Array = field(init=False)
    seen: NDArray[np.bool_] = field(init=False)  # (n, m): robot was told of obstacle
    seen_stopped: NDArray[np.bool_] = field(init=False)  # (n, n): a was told of stopped b
    seen_free: NDArray[np.bool_] = field(init=False)  # (n, n): a has seen free-running b
    neighbours: NDArray[np.bool_] = field(init=False)  # (n, n): b is a's neighbour
    _down: NDArray[np.int64] = field(init=False)  # (n, n): steps a neighbour's link is down
    collisions: int = field(init=False, default=0)
    fcl_queries: dict[str, int] = field(init=False, default_factory=dict)
    _touching: set[tuple[str, str]] = field(init=False, default_factory=set)
    _traj: Array = field(init=False)  # (n, W, 3) padded with t = +inf
    _count: NDArray[np.int64] = field(init=False)  # waypoints per robot (0: none)

    def __post_init__(self) -> None:
        n, m = len(self.ids), len(self.obstacles.ids)
        self.index = {r: i for i, r in enumerate(self.ids)}
        self.arrived = np.zeros(n, dtype=bool)
        self.stopped = np.zeros(n, dtype=bool)
        self.free = np.zeros(n, dtype=bool) if self.free is None else np.asarray(self.free,
                                                                              dtype=bool)
        self.velocity = np.zeros_like(self.position)
        self.seen = np.zeros((n, m), dtype=bool)
        self.seen_stopped = np.zeros((n, n), dtype=bool)
        self.seen_free = np.zeros((n, n), dtype=bool)
        self.neighbours = np.zeros((n, n), dtype=bool)
        self._down = np.zeros((n, n), dtype=np.int64)
        self._traj = np.full((n, 4, 3), np.inf)
        self._count = np.zeros(n, dtype=np.int64)
        self.fcl_queries = {"collide": 0, "sense": 0}
        obs = self.obstacles
        # The static bodies' FCL objects, built once; owners are n + obstacle index.
        self._parts: dict[int, list[FclPart]] = {j: shapes.fcl_parts(b)
                                                 for j, b in obs.bodies.items()}
        static_discs = [j for j in obs.discs.tolist() if j not in obs.motions]
        self._static = Scene(
            [(n + j, p) for j, parts in self._parts.items() for p in parts]
            + [(n + j, shapes.disc(*obs.start[j], obs.radius[j])) for j in static_discs])
        self._shape_scene = Scene([(n + j, p) for j, parts in self._parts.items() for p in parts])

    @classmethod
    def from_scenario(cls, scenario: Scenario, *, exact_circles: bool = True) -> World:
        robots = scenario.robots
        world = cls._of(scenario, exact_circles)
        for i, r in enumerate(robots):  # a free-running robot's way is known from the start
            if r.free is not None and len(r.free.trajectory) > 1:
                world.set_trajectory(i, np.array(r.free.trajectory, dtype=float))
        return world

    @classmethod
    def _of(cls, scenario: Scenario, exact_circles: bool) -> World:
        robots = scenario.robots
        return cls(ids=[r.id for r in robots],
                   free=np.array([r.free is not None for r in robots], dtype=bool),
                   position=np.array([r.source for r in robots], dtype=float).reshape(-1, 2),
                   destination=np.array([r.destination for r in robots],
                                        dtype=float).reshape(-1, 2),
                   vmax=np.array([r.max_velocity for r in robots], dtype=float),
                   radius=np.array([r.radius for r in robots], dtype=float),
                   obstacles=Obstacles.from_scenario(scenario.obstacles),
                   visual_range=scenario.sensors.visual_range,
                   neighbour_timeout_steps=max(1, math.ceil(
                       scenario.sensors.neighbour_timeout_s * 1000.0 / scenario.step_ms - 1e-9)),
                   leave_on_arrival=scenario.on_arrival == "leave",
                   exact_circles=exact_circles)

    # -- trajectories -----------------------------------------------------------------------
    def set_trajectory(self, robot: int, waypoints: Array) -> None:
        """The robot's newest trajectory (validated ``(k, 3)`` array of ``[t, x, y]``); a
        stopped robot's is ignored."""
        if self.stopped[robot]:
            return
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

    def trajectory_ahead(self, robot: int, t: float, most: int) -> list[list[float]] | None:
        """The robot's trajectory from ``t`` on, at most ``most`` waypoints (a free-running
        robot's trace may hold thousands: what a message may carry is its next ones)."""
        c = int(self._count[robot])
        if not c:
            return None
        w = self._traj[robot, :c]
        later = w[w[:, 0] > t][: most - 1]
        here = [t, *self._target_of(robot, t).tolist()] if w[0, 0] <= t else w[0].tolist()
        return [here, *later.tolist()] if w[0, 0] <= t else w[:most].tolist()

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

    def _target_of(self, robot: int, t: float) -> Array:
        w = self._traj[robot, : self._count[robot]]
        return np.array([np.interp(t, w[:, 0], w[:, 1]), np.interp(t, w[:, 0], w[:, 2])])

    # -- the step ---------------------------------------------------------------------------
    @property
    def present(self) -> NDArray[np.bool_]:
        """Robots in the field (an arrived robot that left is not)."""
        return ~(self.arrived & self.leave_on_arrival)

    def stop_robots(self, ids: Iterable[str]) -> list[int]:
        """Stop the named robots where they are (out of the run); the indices newly stopped.

        Idempotent; names that are not robots, and robots that arrived and left the field, are
        passed over. A stopped robot keeps its place in the field (it is ``present``) but no
        trajectory, no velocity and no radio.
        """
        new = [i for i in dict.fromkeys(self.index.get(r) for r in ids)
               if i is not None and not self.stopped[i] and self.present[i]]
        if new:
            self.stopped[new] = True
            self._traj[new] = np.inf
            self._count[new] = 0
            self.velocity[new] = 0.0
        return new

    def advance(self, t_from: float, t_to: float) -> tuple[list[Collision], list[int]]:
        """Move every robot from ``t_from`` to ``t_to``; the collisions begun and the arrivals."""
        dt = t_to - t_from
        old = self.position
        in_field = self.present
        moving = in_field & ~self.arrived & ~self.stopped
        target = self.targets(t_to)
        step = target - old
        dist = np.linalg.norm(step, axis=1)
        cap = self.vmax * dt * (1.0 + _SPEED_SLACK)
        scale = np.divide(cap, dist, out=np.ones_like(dist), where=dist > cap)
        new = np.where(moving[:, None], old + step * scale[:, None], old)
        self.velocity = (new - old) / dt if dt > 0 else np.zeros_like(old)
        pieces = self._robot_pieces(old, new, moving, cap, t_from, t_to)
        now = moving & ~self.free & (np.linalg.norm(new - self.destination, axis=1)
                                     < ARRIVE_EPS_M)
        if self.leave_on_arrival:
            for i in np.flatnonzero(now).tolist():
                pieces[i] = self._until_arrival(pieces[i], self.destination[i])
        collisions = self._collisions(pieces, in_field, t_from, t_to)
        self.position = new
        self.arrived |= now
        return collisions, np.flatnonzero(now).tolist()

    @staticmethod
    def _until_arrival(pieces: list[_Piece], destination: Array) -> list[_Piece]:
        """A robot that leaves on arrival is in the field until it reaches its destination,
        not until the step ends: its neighbours plan round it as gone after its trajectory's
        last waypoint (``leaves``), and the lower-priority robots pass where it docked soon
        after (scenario 4's grazes at 1.96-1.997 m, all in the step a robot arrived in)."""
        at_goal = [bool(np.linalg.norm(p.p0 - destination) < ARRIVE_EPS_M
                        and np.linalg.norm(p.p1 - destination) < ARRIVE_EPS_M) for p in pieces]
        keep = len(pieces)
        while keep > 1 and at_goal[keep - 1]:  # the standing at the destination after arrival
            keep -= 1
        return pieces[:keep]

    def _robot_pieces(self, old: Array, new: Array, moving: NDArray[np.bool_], cap: Array,
                      t_from: float, t_to: float) -> dict[int, list[_Piece]]:
        """Each robot's motion in the step: through its trajectory's waypoints when that path
        is within its speed, else the (capped) straight line."""
        pieces = {i: [_Piece(t_from, t_to, old[i], new[i])] for i in range(len(self.ids))}
        times = self._traj[:, :, 0]
        inner = moving & ((times > t_from) & (times < t_to)).any(axis=1)
        for i in np.flatnonzero(inner).tolist():
            turns = [float(t) for t in times[i, : self._count[i]] if t_from < t < t_to]
            path = _polyline(t_from, t_to, old[i], turns, lambda t, i=i: self._target_of(i, t),
                             new[i])
            length = sum(float(np.linalg.norm(p.p1 - p.p0)) for p in path)
            on_plan = np.allclose(new[i], self._target_of(i, t_to), atol=1e-12)
            if length <= cap[i] + _LENGTH_SLACK_M and on_plan:
                pieces[i] = path
        return pieces

    def _obstacle_pieces(self, t_from: float, t_to: float) -> dict[int, list[_Piece]]:
        obs = self.obstacles
        return {j: _polyline(t_from, t_to, m.position_at(t_from), m.turns_between(t_from, t_to),
                             m.position_at, m.position_at(t_to))
                for j, m in obs.motions.items()}

    def sense_obstacles(self, t: float) -> list[Sighting]:
        """Obstacles that come into a robot's visual range for the first time at ``t``."""
        self.fcl_queries["sense"] = 0
        n, obs = len(self.ids), self.obstacles
        if len(obs.ids) == 0:
            return []
        centres = obs.positions_at(t)
        d = np.linalg.norm(self.position[:, None, :] - centres[None, :, :], axis=2)
        gap = np.full_like(d, np.inf)
        looking = self.present & ~self.stopped & ~self.seen.all(axis=1)
        discs = obs.discs
        if len(discs) and self.exact_circles:
            gap[:, discs] = d[:, discs] - obs.radius[None, discs]
        fcl_discs = len(discs) > 0 and not self.exact_circles
        if not (fcl_discs or obs.bodies) or not looking.any():
            return self._sighted(gap, d, looking)
        probes = Scene([(int(i), shapes.disc(*self.position[i], self.visual_range))
                        for i in np.flatnonzero(looking)])
        if fcl_discs:
            circles = Scene([(n + int(j), shapes.disc(*centres[j], obs.radius[j])) for j in discs])
            for i, o in probes.touching(circles):
                gap[i, o - n] = d[i, o - n] - obs.radius[o - n]
            self.fcl_queries["sense"] += circles.queries
        if obs.bodies:
            for i, o in probes.touching(self._shape_scene):
                j = o - n
                if not self.seen[i, j]:
                    gap[i, j] = shapes.point_gap(obs.bodies[j], self.position[i], self._parts[j])
                    self.fcl_queries["sense"] += len(self._parts[j])
        self.fcl_queries["sense"] += probes.queries
        return self._sighted(gap, d, looking)

    def _sighted(self, gap: Array, d: Array, looking: NDArray[np.bool_]) -> list[Sighting]:
        new = (gap <= self.visual_range) & ~self.seen & looking[:, None]
        self.seen |= new
        return [Sighting(int(r), int(o), float(d[r, o]), float(gap[r, o]))
                for r, o in zip(*np.nonzero(new), strict=True)]

    def sense_stopped(self, t: float) -> list[StoppedSighting]:
        """Stopped robots that come into another robot's visual range for the first time at
        ``t``: seen as a static disc, once per (observer, stopped robot)."""
        return self._first_sightings(self.stopped & self.present, self.present & ~self.stopped,
                                     self.seen_stopped)

    def sense_free(self, t: float) -> list[StoppedSighting]:
        """Free-running robots that come into a stepped robot's visual range for the first
        time at ``t``, once per (observer, free robot): its program speaks no protocol, so it
        is seen, as a moving body, not heard (over a CONDUIT it is also a neighbour)."""
        return self._first_sightings(self.free & self.present & ~self.stopped,
                                     self.present & ~self.stopped & ~self.free, self.seen_free)

    def _first_sightings(self, seen_ones: NDArray[np.bool_], looking: NDArray[np.bool_],
                         told: NDArray[np.bool_]) -> list[StoppedSighting]:
        """Robots of ``seen_ones`` within a ``looking`` robot's visual range (to their edge)
        that it has not been ``told`` of (n × n, updated)."""
        cols = np.flatnonzero(seen_ones)
        if len(cols) == 0:
            return []
        d = np.linalg.norm(self.position[:, None, :] - self.position[None, cols, :], axis=2)
        gap = d - self.radius[None, cols]
        new = (gap <= self.visual_range) & ~told[:, cols] & looking[:, None]
        rows, which = np.nonzero(new)
        told[rows, cols[which]] = True
        return [StoppedSighting(int(r), int(cols[c]), float(d[r, c]), float(gap[r, c]))
                for r, c in zip(rows, which, strict=True)]

    def neighbourhood(self, connected: list[tuple[str, str]] | None
                      ) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
        """(appeared, disappeared) ordered pairs (robot, neighbour) from the connected pairs.

        A stopped robot's pairs are down whatever ``connected`` says (its radio is off): it
        appears to nobody, and disappears from its neighbours after the timeout."""
        up = np.zeros_like(self.neighbours)
        ij = self._pair_indices(connected or [])
        if len(ij):
            up[ij[:, 0], ij[:, 1]] = True
        present = self.present
        here = present[:, None] & present[None, :]
        live = present & ~self.stopped
        up &= live[:, None] & live[None, :]
        np.fill_diagonal(up, False)
        self._down = np.where(self.neighbours & ~up, self._down + 1, 0)
        now = up | (self.neighbours & here & (self._down < self.neighbour_timeout_steps))
        appeared = list(zip(*np.nonzero(now & ~self.neighbours), strict=True))
        gone = list(zip(*np.nonzero(self.neighbours & ~now), strict=True))
        self.neighbours = now
        self._down[~now] = 0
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
    def _collisions(self, robot_pieces: dict[int, list[_Piece]], in_field: NDArray[np.bool_],
                    t_from: float, t_to: float) -> list[Collision]:
        n, obs = len(self.ids), self.obstacles
        pieces: dict[int, list[_Piece]] = {i: robot_pieces[i] for i in np.flatnonzero(in_field)}
        pieces.update({n + j: p for j, p in self._obstacle_pieces(t_from, t_to).items()})
        reach = np.concatenate([self.radius, obs.radius])
        # Broad phase: everything that moves (one capsule per linear piece) against itself and
        # against the static bodies' tree.
        movers = Scene([(b, shapes.swept_disc(p.p0, p.p1, reach[b]))
                        for b, ps in pieces.items() for p in ps])
        candidates = sorted(movers.touching() | movers.touching(self._static))
        queries = movers.queries
        touching: dict[tuple[str, str], Collision] = {}
        for a, b in candidates:
            if a >= n:
                continue  # obstacles touching each other are scenery
            if b >= n and (b - n) in obs.bodies:  # FCL has decided: the shape stands still
                j = b - n
                centre = min(shapes.distance(shapes.swept_disc(p.p0, p.p1, 0.0), part)
                             for p in pieces[a] for part in self._parts[j])
                queries += len(pieces[a]) * len(self._parts[j])
                touching[(self.ids[a], obs.ids[j])] = Collision(
                    self.ids[a], obs.ids[j], centre, float(self.radius[a]))
                continue
            other = pieces.get(b) or [_Piece(t_from, t_to, obs.start[b - n], obs.start[b - n])]
            closest = _approach(pieces[a], other)
            if self.exact_circles:
                hit = closest < reach[a] + reach[b]
            else:
                hit = self._fcl_discs_touch(pieces[a], other, reach[a], reach[b])
                queries += len(pieces[a]) * len(other)
            if hit:
                name = self.ids[b] if b < n else obs.ids[b - n]
                touching[(self.ids[a], name)] = Collision(self.ids[a], name, closest,
                                                          float(reach[a] + reach[b]))
        self.fcl_queries["collide"] = queries
        begun = [c for pair, c in touching.items() if pair not in self._touching]
        self._touching = set(touching)
        self.collisions += len(begun)
        return begun

    @staticmethod
    def _fcl_discs_touch(a: list[_Piece], b: list[_Piece], ra: float, rb: float) -> bool:
        """FCL on the relative motion: b's path as seen from a is linear per common interval, so
        a capsule of b's radius along it against a's disc at the origin is exact."""
        for pa, pb in itertools.product(a, b):
            lo, hi = max(pa.t0, pb.t0), min(pa.t1, pb.t1)
            if hi < lo:
                continue
            rel0, rel1 = _at(pb, lo) - _at(pa, lo), _at(pb, hi) - _at(pa, hi)
            if shapes.touches(shapes.swept_disc(rel0, rel1, rb), shapes.disc(0.0, 0.0, ra)):
                return True
        return False


def closest_approach(a0: Array, a1: Array, b0: Array, b1: Array) -> Array:
    """(len(a), len(b)) least centre distance while every body moves linearly from 0 to 1."""
    rel = a0[:, None, :] - b0[None, :, :]
    drel = (a1 - a0)[:, None, :] - (b1 - b0)[None, :, :]
    dd = np.einsum("ijk,ijk->ij", drel, drel)
    s = np.clip(np.divide(-np.einsum("ijk,ijk->ij", rel, drel), dd, out=np.zeros_like(dd),
                          where=dd > 0), 0.0, 1.0)
    return np.linalg.norm(rel + s[:, :, None] * drel, axis=2)
