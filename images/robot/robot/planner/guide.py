"""A guide through static obstacles for the planner's goal-directed samples (walls, doorways).

Among discs the straight line to the goal, or a detour past the one disc in the way, is a good
aim. Among walls it is not: the way from one room to another goes through doorways, often away
from the goal first, and neither the straight line nor the bounding circle of a 7 m wall says
where the gap is. So when a problem has shapes the planner aims along a *guide*: the shortest
way to the goal on a grid over the plane, around the static obstacles the robot knows.

The grid's free cells are the centres where a disc of ``shrink`` × the robot's radius touches no
static obstacle, rasterised in numpy (:func:`runespace.shapes.convex_gap`, tested against FCL):
thousands of cells at once, where FCL would take a Python call each. The shrink keeps a doorway
barely wider than the robot open on the grid; the guide is only where samples are aimed, every
edge is still checked exactly (FCL for shapes). Distances to the goal are a wavefront over the
8-neighbour grid, relaxed in numpy until nothing changes; each cell then knows the cell a few
metres further along the way (pointer jumping), which is the aim. A robot replans often with
the same knowledge, so the last few guides are kept (:func:`guide_for`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from robot.planner.collision import Disc
from robot.planner.fcl_obstacles import StaticShape, StaticShapeSet
from runespace.shapes import Circle, convex_gap, convex_parts

Array = NDArray[np.float64]

#: Most grid cells a guide may have; a larger field gets coarser cells.
MAX_CELLS = 40_000
_STEPS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


class Guide:
    """The shortest grid way to ``goal`` from every free cell, and an aim point along it."""

    def __init__(self, radius: float, static: Sequence[Disc], shapes: Sequence[StaticShape],
                 source: Array, goal: Array, *, shrink: float = 0.75, ahead_m: float = 3.0,
                 margin: float = 1e-6) -> None:
        lo, hi = _extent(static, shapes, source, goal, radius)
        size = hi - lo
        self.res = max(0.4 * radius, math.sqrt(float(size[0] * size[1]) / MAX_CELLS))
        self.origin = lo
        nx, ny = (math.ceil(float(v) / self.res) + 1 for v in size)
        self.shape = (nx, ny)
        gx, gy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        centres = self.origin + np.column_stack([gx.ravel(), gy.ravel()]) * self.res
        free = _free_cells(centres, (nx, ny), radius * shrink + margin, static, shapes)
        gi, gj = self._cell(goal[None])
        goal_cell = (int(gi[0]), int(gj[0]))
        free[goal_cell] = True
        self.free = free
        self.distance_field = _wavefront(free, goal_cell, self.res)
        self._next = _descent(self.distance_field, self.res)
        jump = self._next
        for _ in range(max(1, round(ahead_m / self.res)) - 1):
            jump = self._next.ravel()[jump]
        self._ahead = jump
        self._centres = centres
        self._known, self._known_d = _nearest_known(self.distance_field, self.res)
        self.goal = np.asarray(goal, dtype=float)


    def _cell(self, pos: Array) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        q = np.rint((np.atleast_2d(pos) - self.origin) / self.res).astype(np.int64)
        return (np.minimum(np.maximum(q[:, 0], 0), self.shape[0] - 1),
                np.minimum(np.maximum(q[:, 1], 0), self.shape[1] - 1))

    def _known_cells(self, pos: Array) -> tuple[NDArray[np.int64], Array]:
        """Flat index of each position's cell, or of its nearest neighbour with a distance, and
        that distance (inf: the guide knows no way from there)."""
        flat = np.ravel_multi_index(self._cell(pos), self.shape)
        return self._known.ravel()[flat], self._known_d.ravel()[flat]

    def distance(self, pos: Array) -> Array:
        """Length of the guide's way to the goal from each position (straight line where the
        guide knows no way, times three: such a place is not promising)."""
        _, d = self._known_cells(pos)
        straight = np.hypot(*(np.atleast_2d(pos) - self.goal).T)
        return np.where(np.isfinite(d), d, 3.0 * straight)

    def aim(self, pos: Array) -> Array:
        """Where to head from each position: a few metres along the way (the goal if the guide
        knows no way from there)."""
        cell, d = self._known_cells(pos)
        target = self._centres[self._ahead.ravel()[cell]]
        return np.where(np.isfinite(d)[:, None], target, self.goal)


@functools.lru_cache(maxsize=4)
def _cached(radius: float, static: tuple[Disc, ...], shapes: tuple[StaticShape, ...],
            source: tuple[float, float], goal: tuple[float, float]) -> Guide:
    return Guide(radius, static, shapes, np.asarray(source, float), np.asarray(goal, float))


def guide_for(radius: float, static: Sequence[Disc], shapes: Sequence[StaticShape],
              source: Sequence[float], goal: Sequence[float]) -> Guide | None:
    """A guide when there are shapes to find a way through (None among discs only).

    The source only widens the grid, so it is rounded to the grid's scale for the cache: a robot
    that replans as it moves reuses its guide until it learns of another obstacle.
    """
    if not shapes:
        return None
    near = (round(float(source[0]) / 8.0) * 8.0, round(float(source[1]) / 8.0) * 8.0)
    return _cached(float(radius), tuple(static), tuple(shapes), near,
                   (float(goal[0]), float(goal[1])))


def _free_cells(centres: Array, grid: tuple[int, int], reach: float, static: Sequence[Disc],
                shapes: Sequence[StaticShape]) -> NDArray[np.bool_]:
    free = np.ones(len(centres), dtype=bool)
    for d in static:
        free &= np.hypot(centres[:, 0] - d.x, centres[:, 1] - d.y) >= d.radius + reach
    for shape in shapes:
        if isinstance(shape, Circle):
            free &= np.hypot(*(centres - shape.centre).T) >= shape.radius + reach
            continue
        for corners in convex_parts(shape):
            lo, hi = corners.min(axis=0) - reach, corners.max(axis=0) + reach
            near = np.flatnonzero(np.all((centres >= lo) & (centres <= hi), axis=1) & free)
            if len(near):
                free[near] = convex_gap(centres[near], corners) >= reach
    return free.reshape(grid)


def _extent(static: Sequence[Disc], shapes: Sequence[StaticShape], source: Array, goal: Array,
            radius: float) -> tuple[Array, Array]:
    lo, hi = StaticShapeSet(shapes).extent
    pts = [source[None], goal[None], lo, hi]
    if static:
        d = np.array([[s.x, s.y, s.radius] for s in static])
        pts += [d[:, :2] - d[:, 2:], d[:, :2] + d[:, 2:]]
    allp = np.vstack(pts)
    pad = 2.0 * radius
    return allp.min(axis=0) - pad, allp.max(axis=0) + pad


def _wavefront(free: NDArray[np.bool_], goal: tuple, res: float) -> Array:
    """Grid distance from ``goal`` over free cells (8 neighbours), relaxed to a fixed point."""
    d = np.full(free.shape, np.inf)
    d[goal] = 0.0
    blocked = ~free
    for _ in range(4 * sum(free.shape)):
        new = d.copy()
        for di, dj in _STEPS:
            step = res * math.hypot(di, dj)
            src = d[max(-di, 0): d.shape[0] - max(di, 0), max(-dj, 0): d.shape[1] - max(dj, 0)]
            dst = new[max(di, 0): d.shape[0] - max(-di, 0), max(dj, 0): d.shape[1] - max(-dj, 0)]
            np.minimum(dst, src + step, out=dst)
        new[blocked] = np.inf
        new[goal] = 0.0
        if np.array_equal(new, d):
            break
        d = new
    return d


def _nearest_known(d: Array, res: float) -> tuple[NDArray[np.int64], Array]:
    """For every cell: itself if the guide knows a way from it, else its neighbour that does
    with the least distance (a free position can round to a blocked cell), and the distance."""
    nx, ny = d.shape
    gi, gj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    best = np.ravel_multi_index((gi, gj), d.shape)
    best_d = d.copy()
    for di, dj in _STEPS:
        ii, jj = np.clip(gi + di, 0, nx - 1), np.clip(gj + dj, 0, ny - 1)
        cand = d[ii, jj] + res * math.hypot(di, dj)
        better = cand < best_d
        best_d = np.where(better, cand, best_d)
        best = np.where(better, np.ravel_multi_index((ii, jj), d.shape), best)
    return best, best_d


def _descent(d: Array, res: float) -> NDArray[np.int64]:
    """For every cell, the flat index of the next cell on its shortest way to the goal (itself
    at the goal and where there is no way)."""
    nx, ny = d.shape
    gi, gj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    here = np.ravel_multi_index((gi, gj), d.shape)
    best_d = np.full(d.shape, np.inf)
    best = here.copy()
    for di, dj in _STEPS:
        ii, jj = gi + di, gj + dj
        inside = (ii >= 0) & (ii < nx) & (jj >= 0) & (jj < ny)
        ii, jj = np.clip(ii, 0, nx - 1), np.clip(jj, 0, ny - 1)
        cand = np.where(inside, d[ii, jj] + res * math.hypot(di, dj), np.inf)
        better = (cand < best_d) & (d[ii, jj] < d)
        best_d = np.where(better, cand, best_d)
        best = np.where(better, np.ravel_multi_index((ii, jj), d.shape), best)
    return best
