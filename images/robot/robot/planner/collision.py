"""Exact collision checks for a disc robot moving linearly among static and moving obstacles.

Why closed form: within a common time interval a robot edge and an obstacle segment both move
linearly, so their *relative* position is linear in time and its closest approach is the
minimum of a quadratic: ``t* = clamp(-d0·dv / |dv|², 0, T)``. Splitting every robot edge at the
obstacles' waypoint times (done implicitly: each obstacle is a table of linear pieces and an edge
is tested against the overlap with every piece) makes the test exact, never sampled. Static discs
are the special case of a zero velocity and reduce to point-to-segment distance. Everything is
vectorised over a batch of edges × obstacle pieces, because the planner asks K edges at a time.

Convention (the thesis' scenarios and the robots' messages): a moving obstacle stands at its first
waypoint before it and at its last waypoint after it, unless it ``leaves_on_arrival``. A robot is
"in collision" when its centre comes closer than the sum of the radii (plus ``margin``) to an
obstacle's centre; touching exactly at the sum of radii is allowed only with ``margin = 0``.

Other static shapes (boxes, convex or concave polygons) are delegated to python-fcl
(``robot.planner.fcl_obstacles``).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from robot.planner.fcl_obstacles import StaticShape, StaticShapeSet
from runespace.trajectory import Trajectory

Array = NDArray[np.float64]

#: Pieces of a moving obstacle shorter than this (seconds) are jumps, not motion.
_JUMP_S = 1e-9
#: Batches up to this many edges use obstacle columns tiled once, up front.
_TILED = 160


@dataclass(frozen=True, slots=True)
class Disc:
    """A static circular obstacle."""

    x: float
    y: float
    radius: float


@dataclass(frozen=True, slots=True)
class MovingDisc:
    """A circular obstacle that follows a trajectory (for example a higher-priority robot)."""

    radius: float
    trajectory: Trajectory
    leaves_on_arrival: bool = False


@dataclass(frozen=True, slots=True)
class _Pieces:
    """Moving obstacles as a flat table of linear pieces ``p(t) = ref + v·(t - t_ref)``.

    ``table`` columns: t_start, t_end, t_ref, x, y, vx, vy, radius; ``columns`` holds them as
    contiguous 1-D arrays (fast to index with the pairs of a batch of edges).
    """

    table: Array
    columns: _Columns


@dataclass(frozen=True, slots=True)
class _Columns:
    t_start: Array
    t_end: Array
    t_ref: Array
    x: Array
    y: Array
    vx: Array
    vy: Array
    reach2: Array  # (obstacle radius + robot radius + margin)²


def _pieces(moving: Sequence[MovingDisc], reach_extra: float) -> _Pieces:
    rows: list[tuple[float, float, float, float, float, float, float, float]] = []
    for obstacle in moving:
        w = obstacle.trajectory.waypoints
        r = obstacle.radius
        t_first, x_first, y_first = w[0]
        rows.append((-np.inf, t_first, t_first, x_first, y_first, 0.0, 0.0, r))
        for (ta, xa, ya), (tb, xb, yb) in itertools.pairwise(w):
            if tb - ta > _JUMP_S:  # a shorter piece is a jump: its ends are covered anyway
                rows.append((ta, tb, ta, xa, ya, (xb - xa) / (tb - ta), (yb - ya) / (tb - ta), r))
        if not obstacle.leaves_on_arrival:
            t_last, x_last, y_last = w[-1]
            rows.append((t_last, np.inf, t_last, x_last, y_last, 0.0, 0.0, r))
    table = np.array(rows, dtype=float).reshape(-1, 8)
    reach = table[:, 7] + reach_extra
    cols = [np.ascontiguousarray(table[:, k]) for k in range(7)]
    return _Pieces(table, _Columns(*cols, reach2=reach * reach))


@dataclass(frozen=True)
class CollisionWorld:
    """Everything one robot knows it must avoid, prepared for batched edge checks."""

    radius: float
    static: Sequence[Disc] = ()
    moving: Sequence[MovingDisc] = ()
    shapes: Sequence[StaticShape] = ()
    margin: float = 1e-6
    _centres: Array = field(init=False, repr=False)
    _cx: Array = field(init=False, repr=False)
    _cy: Array = field(init=False, repr=False)
    _static_reach2: Array = field(init=False, repr=False)
    _pieces: _Pieces = field(init=False, repr=False)
    _shape_set: StaticShapeSet = field(init=False, repr=False)
    _tiles_static: tuple[Array, Array, Array] = field(init=False, repr=False)
    _tiles_pieces: tuple[Array, Array] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        centres = np.array([[d.x, d.y] for d in self.static], dtype=float).reshape(-1, 2)
        reach = np.array([d.radius for d in self.static], dtype=float) + self.radius + self.margin
        object.__setattr__(self, "_centres", centres)
        object.__setattr__(self, "_cx", np.ascontiguousarray(centres[:, 0]))
        object.__setattr__(self, "_cy", np.ascontiguousarray(centres[:, 1]))
        object.__setattr__(self, "_static_reach2", reach**2)
        object.__setattr__(self, "_pieces", _pieces(self.moving, self.radius + self.margin))
        object.__setattr__(self, "_shape_set", StaticShapeSet(self.shapes))
        cols = self._pieces.columns
        object.__setattr__(
            self,
            "_tiles_static",
            tuple(np.tile(a, _TILED) for a in (self._cx, self._cy, self._static_reach2)),
        )
        object.__setattr__(
            self, "_tiles_pieces", (np.tile(cols.t_start, _TILED), np.tile(cols.t_end, _TILED))
        )

    def edges_free(self, p0: Array, ta: Array, p1: Array, tb: Array) -> NDArray[np.bool_]:
        """For each edge ``(p0, ta) → (p1, tb)`` (linear motion), True if it is collision free.

        ``tb`` may be ``inf`` for a robot standing at ``p0 == p1`` for ever.
        """
        p0, p1 = np.atleast_2d(p0), np.atleast_2d(p1)
        ta, tb = np.atleast_1d(ta).astype(float), np.atleast_1d(tb).astype(float)
        free = self.static_edges_free(p0, p1)
        if len(self._pieces.table) and free.any():
            idx = np.flatnonzero(free)
            free[idx] = self._moving_free(p0[idx], ta[idx], p1[idx], tb[idx])
        return free

    def first_static_blockers(self, p0: Array, p1: Array) -> tuple[Array, Array]:
        """For each segment, the nearest static obstacle (as a circle) that blocks it.

        Returns centres ``(E, 2)`` and reaches ``(E,)`` (obstacle radius + robot radius + margin);
        the reach is NaN where nothing blocks. Shapes count by their bounding circles. The
        planner aims samples past these circles; it never uses them to decide collisions.
        """
        shape_c, shape_r = self._shape_set.bounding_circles
        centres = np.vstack([self._centres, shape_c])
        reach = np.concatenate([np.sqrt(self._static_reach2), shape_r + self.radius + self.margin])
        out_c = np.zeros((len(p0), 2))
        out_r = np.full(len(p0), np.nan)
        if len(centres) == 0:
            return out_c, out_r
        u = p1 - p0
        uu = np.maximum(np.sum(u * u, axis=1), 1e-300)[:, None]
        rel = centres[None, :, :] - p0[:, None, :]
        s = np.clip(np.sum(rel * u[:, None, :], axis=2) / uu, 0.0, 1.0)
        gap = np.hypot(*(rel - s[:, :, None] * u[:, None, :]).transpose(2, 0, 1))
        along = np.where(gap < reach[None, :], s, np.inf)
        first = np.argmin(along, axis=1)
        blocked = np.isfinite(along[np.arange(len(p0)), first])
        out_c[blocked] = centres[first[blocked]]
        out_r[blocked] = reach[first[blocked]]
        return out_c, out_r

    def static_edges_free(self, p0: Array, p1: Array) -> NDArray[np.bool_]:
        """For each segment, True if the robot's disc swept along it misses all static obstacles."""
        p0, p1 = np.atleast_2d(p0), np.atleast_2d(p1)
        free = self._static_free(p0, p1)
        if self._shape_set and free.any():
            free[free] = ~self._shape_set.segments_hit(
                p0[free], p1[free], self.radius + self.margin
            )
        return free

    def edge_free(self, p0: Array, ta: float, p1: Array, tb: float) -> bool:
        return bool(self.edges_free(p0, np.array([ta]), p1, np.array([tb]))[0])

    def points_free(self, p: Array, t: Array) -> NDArray[np.bool_]:
        """Clearance > 0: the robot placed at ``p`` at time ``t`` touches nothing."""
        return self.edges_free(p, t, p, t)

    def hold_free(self, p: Array, t_from: float, t_until: float | None) -> bool:
        """True if standing at ``p`` from ``t_from`` until ``t_until`` (None: for ever) is safe."""
        end = np.inf if t_until is None else max(t_until, t_from)
        return self.edge_free(p, t_from, p, end)

    def _static_tiles(self, n: int) -> tuple[Array, Array, Array]:
        k = len(self._cx) * n
        if n > _TILED:
            return np.tile(self._cx, n), np.tile(self._cy, n), np.tile(self._static_reach2, n)
        cx, cy, reach2 = self._tiles_static
        return cx[:k], cy[:k], reach2[:k]

    def _piece_tiles(self, n: int) -> tuple[Array, Array]:
        c = self._pieces.columns
        if n > _TILED:
            return np.tile(c.t_start, n), np.tile(c.t_end, n)
        k = len(c.t_start) * n
        t_start, t_end = self._tiles_pieces
        return t_start[:k], t_end[:k]

    # Both checks below work on flat 1-D arrays of (edge, obstacle) pairs built with repeat/tile:
    # at the planner's batch sizes numpy's call overhead is the whole cost, and 2-D broadcasting
    # of an (E, 1) against a (1, M) array measured several times slower than flat operations.

    def _static_free(self, p0: Array, p1: Array) -> NDArray[np.bool_]:
        n_obs = len(self._centres)
        if n_obs == 0:
            return np.ones(len(p0), dtype=bool)
        ux, uy = np.repeat(p1[:, 0] - p0[:, 0], n_obs), np.repeat(p1[:, 1] - p0[:, 1], n_obs)
        cx, cy, reach2 = self._static_tiles(len(p0))
        rx = cx - np.repeat(p0[:, 0], n_obs)
        ry = cy - np.repeat(p0[:, 1], n_obs)
        uu = np.maximum(ux * ux + uy * uy, 1e-300)  # a zero-length edge gives s = 0 below
        s = np.minimum(np.maximum((rx * ux + ry * uy) / uu, 0.0), 1.0)
        dx, dy = rx - s * ux, ry - s * uy
        hit = ~(dx * dx + dy * dy >= reach2)  # NaN (from absurd inputs) counts as a hit
        return ~hit.reshape(len(p0), n_obs).any(axis=1)

    def _moving_free(self, p0: Array, ta: Array, p1: Array, tb: Array) -> NDArray[np.bool_]:
        c = self._pieces.columns
        n_pc = len(c.t_start)
        span = tb - ta
        moves = np.isfinite(span) & (span > 0)
        inv = np.divide(1.0, span, out=np.zeros_like(span), where=moves)
        vx, vy = (p1[:, 0] - p0[:, 0]) * inv, (p1[:, 1] - p0[:, 1]) * inv
        # The (edge, piece) pairs that share some time, as flat indices e * n_pc + m.
        t_start, t_end = self._piece_tiles(len(ta))
        overlap = (np.repeat(ta, n_pc) <= t_end) & (np.repeat(tb, n_pc) >= t_start)
        pair = np.flatnonzero(overlap)
        if len(pair) == 0:
            return np.ones(len(p0), dtype=bool)
        e, m = np.divmod(pair, n_pc)
        ta_e, vx_e, vy_e = ta[e], vx[e], vy[e]
        lo = np.maximum(ta_e, c.t_start[m])
        length = np.minimum(tb[e], c.t_end[m]) - lo
        since_a, since_ref = lo - ta_e, lo - c.t_ref[m]
        # Relative position at the start of the common interval, and relative velocity.
        ovx, ovy = c.vx[m], c.vy[m]
        dvx, dvy = vx_e - ovx, vy_e - ovy
        dx = (p0[e, 0] + vx_e * since_a) - (c.x[m] + ovx * since_ref)
        dy = (p0[e, 1] + vy_e * since_a) - (c.y[m] + ovy * since_ref)
        a = dvx * dvx + dvy * dvy
        # a == 0: constant distance (and possibly an endless interval), so take its start.
        t_star = np.divide(-(dx * dvx + dy * dvy), a, out=np.zeros_like(a), where=a > 0)
        t_star = np.minimum(np.maximum(t_star, 0.0), length)
        cx, cy = dx + dvx * t_star, dy + dvy * t_star
        hit = ~(cx * cx + cy * cy >= c.reach2[m])  # NaN counts as a hit
        free = np.ones(len(p0), dtype=bool)
        free[e[hit]] = False
        return free


def trajectory_collides(
    traj: Trajectory,
    static: Sequence[Disc],
    moving: Sequence[MovingDisc],
    radius: float,
    *,
    shapes: Sequence[StaticShape] = (),
    since: float | None = None,
    hold_after_arrival: float | None = None,
    margin: float = 0.0,
) -> bool:
    """True if a robot of ``radius`` following ``traj`` comes closer than the sum of radii.

    Only the part of ``traj`` from ``since`` on is checked (default: all of it). After its last
    waypoint the robot stands there for ``hold_after_arrival`` seconds (None: for ever).
    """
    world = CollisionWorld(radius, static, moving, shapes, margin=margin)
    return not _trajectory_free(world, traj, since, hold_after_arrival)


def _trajectory_free(
    world: CollisionWorld,
    traj: Trajectory,
    since: float | None,
    hold_after_arrival: float | None,
) -> bool:
    w = traj.waypoints
    if since is not None and since > traj.start_time:
        later = w[w[:, 0] > since]
        w = np.vstack([[since, *traj.position_at(since)], later])
    if len(w) > 1 and not world.edges_free(w[:-1, 1:], w[:-1, 0], w[1:, 1:], w[1:, 0]).all():
        return False
    t_end, p_end = float(w[-1, 0]), w[-1, 1:]
    until = None if hold_after_arrival is None else t_end + hold_after_arrival
    return world.hold_free(p_end, t_end, until)
