"""Static obstacles that are not discs (boxes, convex polygons), checked with python-fcl.

Discs have an exact closed form (``robot.planner.collision``); other shapes go to FCL. A static
obstacle does not care *when* the robot passes, so a robot edge is the stadium the robot's disc
sweeps: an FCL ``Capsule`` lying in the plane (a ``Sphere`` for a zero-length edge, i.e. waiting),
tested against the obstacle extruded into a tall prism. Continuous collision is not used (it
missed contacts with some shapes on these machines), and every query gets fresh
``CollisionRequest``/``CollisionResult`` objects because FCL accumulates into a reused result.
A bounding circle per shape filters out far edges before FCL is called.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import fcl
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: Half height of the prisms the 2-D shapes are extruded into (the robot lives at z = 0).
_HALF_HEIGHT = 10.0
_Y_TO_X = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # capsule z axis → x


@dataclass(frozen=True, slots=True)
class BoxObstacle:
    """A rectangle centred at ``(x, y)``, rotated by ``angle_deg`` counter-clockwise."""

    x: float
    y: float
    width: float
    height: float
    angle_deg: float = 0.0

    def corners(self) -> Array:
        a = math.radians(self.angle_deg)
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        half = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [self.width / 2, self.height / 2]
        return half @ rot.T + [self.x, self.y]


@dataclass(frozen=True, slots=True)
class PolygonObstacle:
    """A convex polygon given by its corners (either orientation)."""

    points: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        if len(self.points) < 3:
            raise ValueError("a polygon needs at least 3 points")
        if not is_convex(np.asarray(self.points, dtype=float)):
            raise ValueError("the polygon must be convex (split a concave one into convex parts)")

    def corners(self) -> Array:
        return np.asarray(self.points, dtype=float)


StaticShape = BoxObstacle | PolygonObstacle


def is_convex(pts: Array) -> bool:
    """True for a simple convex polygon with non-zero area (collinear corners allowed)."""
    edges = np.roll(pts, -1, axis=0) - pts
    cross = edges[:, 0] * np.roll(edges[:, 1], -1) - edges[:, 1] * np.roll(edges[:, 0], -1)
    signs = np.sign(cross[np.abs(cross) > 1e-12])
    if len(signs) == 0 or not (np.all(signs > 0) or np.all(signs < 0)):
        return False
    heading = np.arctan2(edges[:, 1], edges[:, 0])
    winding = np.sum(np.angle(np.exp(1j * np.diff(np.append(heading, heading[0])))))
    return bool(abs(abs(winding) - 2 * math.pi) < 1e-6)


def _prism(shape: StaticShape) -> fcl.CollisionObject:
    if isinstance(shape, BoxObstacle):
        geometry = fcl.Box(shape.width, shape.height, 2 * _HALF_HEIGHT)
        a = math.radians(shape.angle_deg)
        rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        return fcl.CollisionObject(geometry, fcl.Transform(rot, [shape.x, shape.y, 0.0]))
    pts = shape.corners()
    n = len(pts)
    verts = np.vstack(
        [
            np.column_stack([pts, np.full(n, -_HALF_HEIGHT)]),
            np.column_stack([pts, np.full(n, _HALF_HEIGHT)]),
        ]
    )
    faces: list[int] = [n, *range(n - 1, -1, -1), n, *range(n, 2 * n)]
    for i in range(n):
        j = (i + 1) % n
        faces += [4, i, j, n + j, n + i]
    geometry = fcl.Convex(verts, n + 2, np.array(faces, dtype=np.int64))
    return fcl.CollisionObject(geometry, fcl.Transform())


def _swept_disc(a: Array, b: Array, radius: float) -> fcl.CollisionObject:
    d = b - a
    length = float(math.hypot(d[0], d[1]))
    if length < 1e-12:
        return fcl.CollisionObject(fcl.Sphere(radius), fcl.Transform([a[0], a[1], 0.0]))
    th = math.atan2(d[1], d[0])
    rz = np.array([[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]])
    centre = (a + b) / 2
    return fcl.CollisionObject(
        fcl.Capsule(radius, length), fcl.Transform(rz @ _Y_TO_X, [centre[0], centre[1], 0.0])
    )


class StaticShapeSet:
    """FCL objects for a set of static shapes, with a bounding-circle pre-filter."""

    def __init__(self, shapes: Sequence[StaticShape]) -> None:
        self._objects = [_prism(s) for s in shapes]
        corners = [s.corners() for s in shapes]
        self._centres = np.array([c.mean(axis=0) for c in corners], dtype=float).reshape(-1, 2)
        self._bound = np.array(
            [np.max(np.linalg.norm(c - c.mean(axis=0), axis=1)) for c in corners], dtype=float
        )

    @property
    def bounding_circles(self) -> tuple[Array, Array]:
        """Centres ``(n, 2)`` and radii ``(n,)`` of circles that contain the shapes."""
        return self._centres, self._bound

    def __bool__(self) -> bool:
        return bool(self._objects)

    def segments_hit(self, p0: Array, p1: Array, radius: float) -> NDArray[np.bool_]:
        """For each segment, True if a disc of ``radius`` swept along it touches a shape."""
        hit = np.zeros(len(p0), dtype=bool)
        if not self._objects or len(p0) == 0:
            return hit
        u = p1 - p0
        uu = np.einsum("ij,ij->i", u, u)
        rel = self._centres[None, :, :] - p0[:, None, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(uu[:, None] > 0, np.einsum("esk,ek->es", rel, u) / uu[:, None], 0.0)
        closest = rel - np.clip(s, 0.0, 1.0)[:, :, None] * u[:, None, :]
        near = np.linalg.norm(closest, axis=2) <= self._bound[None, :] + radius
        for e in np.flatnonzero(near.any(axis=1)):
            swept = _swept_disc(p0[e], p1[e], radius)
            for k in np.flatnonzero(near[e]):
                request, result = fcl.CollisionRequest(), fcl.CollisionResult()
                if fcl.collide(swept, self._objects[k], request, result):
                    hit[e] = True
                    break
        return hit
