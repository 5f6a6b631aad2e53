"""Static obstacles that are not discs (boxes, convex or concave polygons), checked with python-fcl.

Discs have an exact closed form (``robot.planner.collision``); other shapes go to FCL. The shapes
and their FCL form are :mod:`runespace.shapes`' (the Map Manager checks the same ones); this
module is the planner's use of them. A static obstacle does not care *when* the robot passes, so
a robot edge is the stadium the robot's disc sweeps (``runespace.shapes.swept_disc``) tested
against the shape's prisms (one per convex part). Continuous collision is not used (it missed
contacts with some shapes on these machines).

Broad phase, in numpy over a batch of edges at once: an edge is only handed to FCL for the parts
whose axis-aligned box *and* bounding circle its swept disc reaches, and that no edge normal of
the part separates from it (the separating-axis test on the part's own axes; conservative, so
it only ever spares FCL a pair that cannot touch: a robot driving along a wall is not sent to
FCL at every step). A :class:`~runespace.shapes.Circle` is accepted too, so the closed form and
FCL can be tested against each other.
"""

from __future__ import annotations

from collections.abc import Sequence

import fcl
import numpy as np
from numpy.typing import NDArray

from runespace.shapes import (
    Box,
    Circle,
    FclPart,
    Polygon,
    bounding_circle,
    convex_parts,
    fcl_parts,
    is_convex,
    swept_disc,
)

Array = NDArray[np.float64]

#: The planner's names for the shared shapes (same classes: one idea in one place).
BoxObstacle = Box
PolygonObstacle = Polygon
StaticShape = Box | Polygon | Circle

__all__ = ["BoxObstacle", "PolygonObstacle", "StaticShape", "StaticShapeSet", "is_convex"]


class StaticShapeSet:
    """FCL objects for a set of static shapes, with a numpy broad phase in front."""

    def __init__(self, shapes: Sequence[StaticShape]) -> None:
        self._parts: list[FclPart] = []
        centres, bounds, lo, hi = [], [], [], []
        part_corners: list[Array | None] = []
        for shape in shapes:
            parts = fcl_parts(shape)
            corners = _corner_sets(shape, len(parts))
            for part, pts in zip(parts, corners, strict=True):
                self._parts.append(part)
                part_corners.append(pts)
                c = pts.mean(axis=0) if pts is not None else np.array(shape.centre)
                r = (float(np.max(np.linalg.norm(pts - c, axis=1))) if pts is not None
                     else bounding_circle(shape)[1])
                centres.append(c)
                bounds.append(r)
                lo.append(pts.min(axis=0) if pts is not None else c - r)
                hi.append(pts.max(axis=0) if pts is not None else c + r)
        self._centres = np.array(centres, dtype=float).reshape(-1, 2)
        self._bound = np.array(bounds, dtype=float)
        self._lo = np.array(lo, dtype=float).reshape(-1, 2)
        self._hi = np.array(hi, dtype=float).reshape(-1, 2)
        # Separating axes: every part's edge normals, padded with zero normals (which never
        # separate: 0 lies in every span), and the part's extent along each.
        axes = [np.zeros((0, 2)) if pts is None else _edge_normals(pts) for pts in part_corners]
        width = max((len(a) for a in axes), default=0)
        self._normals = np.zeros((len(axes), width, 2))
        self._span = np.zeros((len(axes), width, 2))
        for k, (a, pts) in enumerate(zip(axes, part_corners, strict=True)):
            if pts is not None and len(a):
                proj = pts @ a.T  # (vertices, axes)
                self._normals[k, : len(a)] = a
                self._span[k, : len(a)] = np.column_stack([proj.min(axis=0), proj.max(axis=0)])

    @property
    def bounding_circles(self) -> tuple[Array, Array]:
        """Centres ``(n, 2)`` and radii ``(n,)`` of circles that contain the shapes' parts."""
        return self._centres, self._bound

    @property
    def extent(self) -> tuple[Array, Array]:
        """Axis-aligned bounds ``(n, 2)`` low and high corners of the shapes' parts."""
        return self._lo, self._hi

    def __bool__(self) -> bool:
        return bool(self._parts)

    def segments_hit(self, p0: Array, p1: Array, radius: float) -> NDArray[np.bool_]:
        """For each segment, True if a disc of ``radius`` swept along it touches a shape."""
        hit = np.zeros(len(p0), dtype=bool)
        if not self._parts or len(p0) == 0:
            return hit
        lo = np.minimum(p0, p1) - radius
        hi = np.maximum(p0, p1) + radius
        near = np.all((lo[:, None, :] <= self._hi[None]) & (hi[:, None, :] >= self._lo[None]),
                      axis=2)
        if not near.any():
            return hit
        u = p1 - p0
        uu = np.einsum("ij,ij->i", u, u)
        rel = self._centres[None, :, :] - p0[:, None, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(uu[:, None] > 0, np.einsum("esk,ek->es", rel, u) / uu[:, None], 0.0)
        closest = rel - np.clip(s, 0.0, 1.0)[:, :, None] * u[:, None, :]
        near &= np.linalg.norm(closest, axis=2) <= self._bound[None, :] + radius
        if self._normals.shape[1] and near.any():
            s0 = np.einsum("ej,paj->epa", p0, self._normals)
            s1 = np.einsum("ej,paj->epa", p1, self._normals)
            apart = ((np.maximum(s0, s1) + radius < self._span[None, :, :, 0])
                     | (np.minimum(s0, s1) - radius > self._span[None, :, :, 1]))
            near &= ~apart.any(axis=2)
        request = fcl.CollisionRequest()  # read only; a result accumulates, so it is fresh
        for e in np.flatnonzero(near.any(axis=1)):
            swept = swept_disc(p0[e], p1[e], radius)
            for k in np.flatnonzero(near[e]):
                if fcl.collide(swept.obj, self._parts[k].obj, request, fcl.CollisionResult()):
                    hit[e] = True
                    break
        return hit


def _edge_normals(pts: Array) -> Array:
    """Unit normals of a convex polygon's edges."""
    d = np.roll(pts, -1, axis=0) - pts
    n = np.column_stack([d[:, 1], -d[:, 0]])
    length = np.linalg.norm(n, axis=1)
    return n[length > 1e-12] / length[length > 1e-12, None]


def _corner_sets(shape: StaticShape, n_parts: int) -> list[Array | None]:
    """The corners of each FCL part of ``shape`` (None for a disc), in the parts' order."""
    if isinstance(shape, Circle):
        return [None]
    parts = convex_parts(shape)
    if len(parts) != n_parts:
        raise AssertionError("fcl_parts and convex_parts disagree")
    return list(parts)
