"""Bodies of any shape in the plane, and their python-fcl objects: the geometry every space shares.

The Map Manager (ground-truth collisions, the visual sensor) and the robots' planner (clearance
and link checks) meet the same shapes, so the shapes, their validation and their FCL form live
here once:

* :class:`Circle` — a disc (the thesis' obstacles and every robot);
* :class:`Box` — a rectangle centred at ``(x, y)``, rotated by ``angle_deg`` counter-clockwise;
* :class:`Polygon` — a simple polygon given by its vertices in order (either orientation),
  convex or concave; :func:`polygon_problem` says why a vertex list is not one (fewer than 3
  vertices, coinciding vertices, edges that cross or fold back, zero area).

**FCL form.** FCL is 3-D; the world is a plane at z = 0. A 2-D shape becomes a vertical prism
(±:data:`HALF_HEIGHT`, tall: see there), a disc a sphere centred at z = 0, and a disc swept
along a segment a capsule lying in the plane. This is exact, not an approximation: the nearest
point of a vertical prism to anything centred in the plane lies in the plane too, so
sphere–prism, capsule–prism, sphere–sphere and capsule–sphere distances are the 2-D distances
between the disc (or stadium) and the shape. FCL's primitives are convex, so a concave polygon
is split into convex parts (:func:`convex_parts`: ear clipping, then Hertel–Mehlhorn merging of
the triangles), each its own ``fcl.Convex`` prism; a box is an ``fcl.Box``.

Every query gets a fresh ``CollisionResult`` (FCL accumulates into a reused one; a request is
only read, so it may be shared). :class:`Scene` wraps FCL's broad phase
(``DynamicAABBTreeCollisionManager``) and reports which owners' objects touch, counting the FCL
queries it makes.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import fcl
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
Point = tuple[float, float]

#: Half height of the prisms the 2-D shapes are extruded into (bodies live at z = 0). FCL's
#: distance to a ``Convex`` is right only for points within its height (farther ones get the
#: distance to its top and bottom edges, measured), so the prisms are much taller than any
#: distance asked: 1 km.
HALF_HEIGHT = 1000.0
#: Relative tolerance of the polygon checks (a fraction of the polygon's size).
_REL_EPS = 1e-9
_SQRT_HALF = math.sqrt(0.5)


# -- shapes ---------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Circle:
    """A disc of ``radius`` centred at ``(x, y)``."""

    x: float
    y: float
    radius: float
    kind: str = field(default="circle", init=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"a circle needs a positive radius, not {self.radius}")

    @property
    def centre(self) -> Point:
        return (self.x, self.y)


@dataclass(frozen=True, slots=True)
class Box:
    """A ``width`` × ``height`` rectangle centred at ``(x, y)``, turned ``angle_deg`` CCW."""

    x: float
    y: float
    width: float
    height: float
    angle_deg: float = 0.0
    kind: str = field(default="box", init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"degenerate box: {name} must be greater than 0, not {value}")

    @property
    def centre(self) -> Point:
        return (self.x, self.y)

    def corners(self) -> Array:
        """The four corners, counter-clockwise."""
        a = math.radians(self.angle_deg)
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        half = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [self.width / 2, self.height / 2]
        return half @ rot.T + [self.x, self.y]


@dataclass(frozen=True, slots=True)
class Polygon:
    """A simple polygon, convex or concave, by its vertices in order (either orientation)."""

    points: tuple[Point, ...]
    kind: str = field(default="polygon", init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", tuple((float(x), float(y)) for x, y in self.points))
        problem = polygon_problem(self.points)
        if problem:
            raise ValueError(problem)

    @property
    def centre(self) -> Point:
        """The area centroid."""
        return centroid(self.corners())

    def corners(self) -> Array:
        return np.asarray(self.points, dtype=float)

    @property
    def convex(self) -> bool:
        return is_convex(self.corners())


Shape = Circle | Box | Polygon


# -- polygon geometry -------------------------------------------------------------------------
def signed_area(pts: Array) -> float:
    """Shoelace area: positive for counter-clockwise vertices."""
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def centroid(pts: Array) -> Point:
    """Area centroid of a simple polygon (the vertex mean if it has no area)."""
    a = signed_area(pts)
    if abs(a) < 1e-300:
        m = pts.mean(axis=0)
        return (float(m[0]), float(m[1]))
    x, y = pts[:, 0], pts[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    return (float(np.sum((x + xn) * cross) / (6 * a)), float(np.sum((y + yn) * cross) / (6 * a)))


def _cross(o: Array, a: Array, b: Array) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def _on_segment(p: Array, a: Array, b: Array, eps: float) -> bool:
    return (min(a[0], b[0]) - eps <= p[0] <= max(a[0], b[0]) + eps
            and min(a[1], b[1]) - eps <= p[1] <= max(a[1], b[1]) + eps)


def _segments_meet(a: Array, b: Array, c: Array, d: Array, eps: float) -> bool:
    """Do segments ab and cd share a point (touching counts)? ``eps`` is an area tolerance."""
    d1, d2 = _cross(c, d, a), _cross(c, d, b)
    d3, d4 = _cross(a, b, c), _cross(a, b, d)
    if ((d1 > eps and d2 < -eps) or (d1 < -eps and d2 > eps)) and \
            ((d3 > eps and d4 < -eps) or (d3 < -eps and d4 > eps)):
        return True
    tol = math.sqrt(eps)
    return any(abs(dv) <= eps and _on_segment(p, s, e, tol) for dv, p, s, e in
               ((d1, a, c, d), (d2, b, c, d), (d3, c, a, b), (d4, d, a, b)))


def polygon_problem(points: Sequence[Sequence[float]]) -> str | None:
    """Why ``points`` is not a simple polygon with area, or None. Vertices are named by index."""
    try:
        pts = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        return "vertices must be [x, y] pairs of numbers"
    if pts.ndim != 2 or (len(pts) and pts.shape[1] != 2):
        return "vertices must be [x, y] pairs of numbers"
    n = len(pts)
    if n < 3:
        return f"a polygon needs at least 3 vertices, got {n}"
    if not np.all(np.isfinite(pts)):
        return "vertices must be finite numbers"
    size = float(np.max(np.ptp(pts, axis=0)))
    eps_len = _REL_EPS * max(size, 1.0)
    eps_area = eps_len * max(size, 1.0)
    for i in range(n):
        j = (i + 1) % n
        if math.dist(pts[i], pts[j]) <= eps_len:
            return f"points[{i}] and points[{j}] coincide (a degenerate edge)"
    if all(abs(_cross(pts[0], pts[1], q)) <= eps_area for q in pts[2:]):
        return "degenerate polygon: all its vertices lie on one line"
    for i in range(n):  # an edge and the next one may not double back over each other
        a, b, c = pts[i - 1], pts[i], pts[(i + 1) % n]
        if abs(_cross(a, b, c)) <= eps_area and float(np.dot(b - a, c - b)) < 0:
            return (f"edges points[{(i - 1) % n}]-points[{i}] and points[{i}]-points[{(i + 1) % n}]"
                    " fold back over each other")
    for i, j in itertools.combinations(range(n), 2):
        if j == i + 1 or (i == 0 and j == n - 1):
            continue  # neighbours share a vertex by construction
        if _segments_meet(pts[i], pts[(i + 1) % n], pts[j], pts[(j + 1) % n], eps_area):
            return (f"self-intersecting: edge points[{i}]-points[{(i + 1) % n}] meets edge "
                    f"points[{j}]-points[{(j + 1) % n}]")
    if abs(signed_area(pts)) <= eps_area:
        return "degenerate polygon: its vertices enclose no area"
    return None


def is_convex(pts: Array) -> bool:
    """True for a simple convex polygon with non-zero area (collinear vertices allowed)."""
    edges = np.roll(pts, -1, axis=0) - pts
    cross = edges[:, 0] * np.roll(edges[:, 1], -1) - edges[:, 1] * np.roll(edges[:, 0], -1)
    signs = np.sign(cross[np.abs(cross) > 1e-12])
    if len(signs) == 0 or not (np.all(signs > 0) or np.all(signs < 0)):
        return False
    heading = np.arctan2(edges[:, 1], edges[:, 0])
    winding = np.sum(np.angle(np.exp(1j * np.diff(np.append(heading, heading[0])))))
    return bool(abs(abs(winding) - 2 * math.pi) < 1e-6)


def _ccw(pts: Array) -> Array:
    return pts if signed_area(pts) > 0 else pts[::-1].copy()


def _inside_triangle(p: Array, a: Array, b: Array, c: Array, eps: float) -> bool:
    """``p`` in the counter-clockwise triangle abc, boundary included."""
    return _cross(a, b, p) >= -eps and _cross(b, c, p) >= -eps and _cross(c, a, p) >= -eps


def triangulate(points: Array) -> list[tuple[int, int, int]]:
    """Ear clipping of a simple polygon: counter-clockwise triangles as vertex indices.

    Collinear vertices are dropped when no ear is left (they add no area). O(n³) in the worst
    case, which is nothing for the tens of vertices a floor plan's polygon has.
    """
    pts = np.asarray(points, dtype=float)
    order = list(range(len(pts))) if signed_area(pts) > 0 else list(range(len(pts)))[::-1]
    size = float(np.max(np.ptp(pts, axis=0)))
    eps = _REL_EPS * max(size, 1.0) ** 2
    triangles: list[tuple[int, int, int]] = []
    while len(order) > 3:
        m = len(order)
        for k in range(m):
            a, b, c = order[k - 1], order[k], order[(k + 1) % m]
            if _cross(pts[a], pts[b], pts[c]) <= eps:
                continue  # reflex or flat: not an ear
            if any(_inside_triangle(pts[j], pts[a], pts[b], pts[c], eps)
                   for j in order if j not in (a, b, c)):
                continue
            triangles.append((a, b, c))
            del order[k]
            break
        else:
            flat = [k for k in range(m) if abs(
                _cross(pts[order[k - 1]], pts[order[k]], pts[order[(k + 1) % m]])) <= eps]
            if not flat:
                raise ValueError("polygon cannot be triangulated (is it simple?)")
            del order[flat[0]]
    if len(order) == 3 and _cross(pts[order[0]], pts[order[1]], pts[order[2]]) > eps:
        triangles.append((order[0], order[1], order[2]))
    return triangles


def _convex_indices(pts: Array, idx: list[int]) -> bool:
    m = len(idx)
    return all(_cross(pts[idx[k - 1]], pts[idx[k]], pts[idx[(k + 1) % m]]) >= -1e-12
               for k in range(m))


def _merge(a: list[int], b: list[int]) -> list[list[int]]:
    """``a`` and ``b`` joined across each edge they share (a has u→v where b has v→u)."""
    out = []
    for i in range(len(a)):
        u, v = a[i], a[(i + 1) % len(a)]
        for j in range(len(b)):
            if b[j] == v and b[(j + 1) % len(b)] == u:
                ra = a[i + 1:] + a[:i + 1]  # v … u
                rb = b[j + 1:] + b[:j + 1]  # u … v
                out.append(ra + rb[1:-1])
    return out


def convex_decomposition(points: Array) -> list[Array]:
    """Convex parts (counter-clockwise vertex arrays) whose union is the polygon.

    A convex polygon is its own single part. A concave one is triangulated by ear clipping and
    the triangles are merged across shared edges while the union stays convex (Hertel–Mehlhorn:
    at most four times the fewest parts possible).
    """
    pts = np.asarray(points, dtype=float)
    if is_convex(pts):
        return [_ccw(pts)]
    pieces = [list(t) for t in triangulate(pts)]
    merged = True
    while merged:
        merged = False
        for i, j in itertools.combinations(range(len(pieces)), 2):
            for candidate in _merge(pieces[i], pieces[j]):
                if _convex_indices(pts, candidate):
                    pieces[i] = candidate
                    del pieces[j]
                    merged = True
                    break
            if merged:
                break
    return [pts[p] for p in pieces]


def convex_parts(shape: Shape) -> list[Array]:
    """Convex vertex arrays covering a box or polygon (a circle has none)."""
    if isinstance(shape, Box):
        return [shape.corners()]
    if isinstance(shape, Polygon):
        return convex_decomposition(shape.corners())
    return []


def bounding_circle(shape: Shape) -> tuple[Point, float]:
    """Centre and radius of a circle around the shape (the centre is the shape's own)."""
    if isinstance(shape, Circle):
        return shape.centre, shape.radius
    c = np.asarray(shape.centre)
    return shape.centre, float(np.max(np.linalg.norm(shape.corners() - c, axis=1)))


def convex_gap(points: Array, corners: Array) -> Array:
    """Distance from each point ``(k, 2)`` to a convex polygon (0 inside), in numpy.

    For rasterising many points at once (the planner's guide grid); collision decisions go
    through FCL. Tested to agree with :func:`point_gap`.
    """
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    a = _ccw(np.asarray(corners, dtype=float))
    b = np.roll(a, -1, axis=0)
    ab = b - a
    ap = pts[:, None, :] - a[None, :, :]
    s = np.clip(np.einsum("kej,ej->ke", ap, ab) / np.einsum("ej,ej->e", ab, ab), 0.0, 1.0)
    edge = np.linalg.norm(ap - s[:, :, None] * ab[None], axis=2).min(axis=1)
    inside = np.all(ab[None, :, 0] * ap[:, :, 1] - ab[None, :, 1] * ap[:, :, 0] >= 0, axis=1)
    return np.where(inside, 0.0, edge)


# -- FCL objects ----------------------------------------------------------------------------
@dataclass(frozen=True)
class FclPart:
    """One FCL object and its geometry (FCL reports contacts by geometry)."""

    geometry: Any
    obj: Any


def _rotation_z(theta: float) -> Array:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _prism(pts: Array) -> FclPart:
    """A convex polygon (counter-clockwise) extruded into a vertical prism."""
    n = len(pts)
    c = pts.mean(axis=0)
    local = pts - c
    verts = np.vstack([np.column_stack([local, np.full(n, -HALF_HEIGHT)]),
                       np.column_stack([local, np.full(n, HALF_HEIGHT)])])
    faces: list[int] = [n, *range(n - 1, -1, -1), n, *range(n, 2 * n)]
    for i in range(n):
        j = (i + 1) % n
        faces += [4, i, j, n + j, n + i]
    geometry = fcl.Convex(verts, n + 2, np.array(faces, dtype=np.int64))
    return FclPart(geometry, fcl.CollisionObject(geometry, fcl.Transform([c[0], c[1], 0.0])))


def fcl_parts(shape: Shape) -> list[FclPart]:
    """The shape as FCL objects: a sphere, a box, or one convex prism per convex part."""
    if isinstance(shape, Circle):
        return [disc(shape.x, shape.y, shape.radius)]
    if isinstance(shape, Box):
        geometry = fcl.Box(shape.width, shape.height, 2 * HALF_HEIGHT)
        tf = fcl.Transform(_rotation_z(math.radians(shape.angle_deg)), [shape.x, shape.y, 0.0])
        return [FclPart(geometry, fcl.CollisionObject(geometry, tf))]
    return [_prism(_ccw(p)) for p in convex_parts(shape)]


def disc(x: float, y: float, radius: float) -> FclPart:
    """A disc at ``(x, y)`` (a sphere centred in the plane; radius 0 is a point)."""
    geometry = fcl.Sphere(radius)
    return FclPart(geometry, fcl.CollisionObject(geometry, fcl.Transform([x, y, 0.0])))


def swept_disc(a: Sequence[float], b: Sequence[float], radius: float) -> FclPart:
    """The stadium a disc of ``radius`` sweeps from ``a`` to ``b`` (a disc if they coincide)."""
    ax, ay, bx, by = float(a[0]), float(a[1]), float(b[0]), float(b[1])
    dx, dy = bx - ax, by - ay
    length = math.hypot(dx, dy)
    if length < 1e-12:
        return disc(ax, ay, radius)
    geometry = fcl.Capsule(radius, length)
    # The capsule's axis is z: turn it onto x (a quarter turn about y), then to the heading
    # (about z); as a quaternion (w, x, y, z), qz(heading)·qy(90°), cheaper than matrices.
    half = math.atan2(dy, dx) / 2
    c, s = math.cos(half) * _SQRT_HALF, math.sin(half) * _SQRT_HALF
    tf = fcl.Transform(np.array([c, -s, c, s]), np.array([(ax + bx) / 2, (ay + by) / 2, 0.0]))
    return FclPart(geometry, fcl.CollisionObject(geometry, tf))


def touches(a: FclPart, b: FclPart) -> bool:
    """FCL's narrow phase on two objects (fresh request and result)."""
    return bool(fcl.collide(a.obj, b.obj, fcl.CollisionRequest(), fcl.CollisionResult()))


def distance(a: FclPart, b: FclPart) -> float:
    """FCL's distance of two objects; 0 when they overlap."""
    d = fcl.distance(a.obj, b.obj, fcl.DistanceRequest(), fcl.DistanceResult())
    return max(float(d), 0.0)


def point_gap(shape: Shape, point: Sequence[float], parts: Sequence[FclPart] | None = None,
              ) -> float:
    """Distance from ``point`` to the nearest point of ``shape`` (0 inside), through FCL.

    ``parts`` may pass the shape's FCL objects when the caller keeps them.
    """
    probe = disc(float(point[0]), float(point[1]), 0.0)
    return min(distance(probe, p) for p in (parts or fcl_parts(shape)))


# -- broad phase ----------------------------------------------------------------------------
class Scene:
    """FCL objects in a broad-phase tree (``DynamicAABBTreeCollisionManager``), each with an owner.

    :meth:`touching` asks which owners' objects touch another scene's (or, with no other scene,
    each other's). The broad phase offers the pairs whose bounding boxes overlap; each gets one
    narrow-phase ``fcl.collide`` (with contacts, which name the geometries and so the owners).
    ``queries`` counts the FCL calls made (manager queries and narrow-phase calls).
    """

    def __init__(self, parts: Iterable[tuple[int, FclPart]] = ()) -> None:
        self.manager = fcl.DynamicAABBTreeCollisionManager()
        self.owner: dict[int, int] = {}
        self._parts: list[FclPart] = []
        self.queries = 0
        objects = []
        for owner, part in parts:
            self.owner[id(part.geometry)] = owner
            self._parts.append(part)
            objects.append(part.obj)
        if objects:
            self.manager.registerObjects(objects)
        self.manager.setup()

    def __len__(self) -> int:
        return len(self._parts)

    def touching(self, other: Scene | None = None) -> set[tuple[int, int]]:
        """Owner pairs ``(mine, other's)`` whose objects touch; with no other scene, pairs of my
        own owners ``(a, b)``, a < b, of different owners."""
        found: set[tuple[int, int]] = set()
        if not self._parts or (other is not None and not other._parts):
            return found
        owners = self.owner if other is None else {**other.owner, **self.owner}
        mine = self.owner

        request = fcl.CollisionRequest(num_max_contacts=1, enable_contact=True)

        def narrow(o1: Any, o2: Any, _data: Any) -> bool:
            self.queries += 1
            result = fcl.CollisionResult()
            if fcl.collide(o1, o2, request, result) and result.contacts:
                c = result.contacts[0]
                a, b = owners[id(c.o1)], owners[id(c.o2)]
                if other is None:
                    if a != b:
                        found.add((min(a, b), max(a, b)))
                elif id(c.o1) in mine:
                    found.add((a, b))
                else:
                    found.add((b, a))
            return False

        self.queries += 1
        if other is None:
            self.manager.collide(None, narrow)
        else:
            self.manager.collide(other.manager, None, narrow)
        return found


# -- JSON (scenario files, the Map Manager's messages) ----------------------------------------
def shape_from_json(position: Sequence[float], shape: dict[str, Any]) -> Shape:
    """A shape from the resolved scenario's JSON (``{"kind": "box", "width": …}``) and position.

    Boxes and circles are centred on ``position``; a polygon's vertices are absolute.
    """
    kind = shape.get("kind", "circle")
    x, y = float(position[0]), float(position[1])
    if kind == "circle":
        return Circle(x, y, float(shape["radius"]))
    if kind == "box":
        return Box(x, y, float(shape["width"]), float(shape["height"]),
                   float(shape.get("angle_deg", 0.0)))
    if kind == "polygon":
        return Polygon(tuple((float(p[0]), float(p[1])) for p in shape["points"]))
    raise ValueError(f"unknown shape kind {kind!r}")


def shape_to_json(shape: Shape) -> dict[str, Any]:
    """The JSON form :func:`shape_from_json` reads (position apart)."""
    if isinstance(shape, Circle):
        return {"kind": "circle", "radius": shape.radius}
    if isinstance(shape, Box):
        return {"kind": "box", "width": shape.width, "height": shape.height,
                "angle_deg": shape.angle_deg}
    return {"kind": "polygon", "points": [tuple(p) for p in shape.points]}
