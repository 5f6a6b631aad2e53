"""The resolved scenario: frozen domain objects with every default and preset filled in.

This is what the master, the Map Manager, the robots and the channel model consume. Nothing in
here is optional-because-unresolved: the environment carries concrete α, σ and radio settings,
random placement has become concrete robots and obstacles, and every robot has its own radius,
speed and priority. Coordinates are metres in the field's frame; times are seconds unless a name
says ``_ms``.

Obstacle shapes are a union (:data:`Shape`): :class:`Circle`, :class:`Box` (centred on the
obstacle's position, rotated) and :class:`Polygon` (absolute vertices, convex or concave; the
obstacle's position is its centroid). Code that needs a size uses ``bounding_radius``; geometry
(distances, collisions, FCL) is :mod:`runespace.shapes`'s, the one place every space shares.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rune_master.definitions.errors import Position
from runespace import shapes

Point = tuple[float, float]


@dataclass(frozen=True, slots=True)
class Radio:
    pt_dbm: float
    antenna_gain_dbi: float
    adapter: str
    standard: str
    channel: int
    packet_size: int
    internal_delay_ms: float


@dataclass(frozen=True, slots=True)
class Environment:
    """WLAN conditions: QOMET's α, σ (dB), wall loss and noise, and the radio.

    When a link counts as gone is not a setting: :func:`channel.connected` is the one definition.
    """

    preset: str | None
    alpha: float
    sigma: float
    wall_db: float
    noise_dbm: float
    radio: Radio
    interference: bool = True


@dataclass(frozen=True, slots=True)
class Robot:
    id: str
    priority: int
    radius: float
    source: Point
    destination: Point
    max_velocity: float
    where: Position | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True, slots=True)
class Circle:
    radius: float
    kind: str = field(default="circle", init=False)

    @property
    def bounding_radius(self) -> float:
        return self.radius


@dataclass(frozen=True, slots=True)
class Box:
    """A ``width`` × ``height`` rectangle centred on the obstacle, turned ``angle_deg`` CCW."""

    width: float
    height: float
    angle_deg: float = 0.0
    kind: str = field(default="box", init=False)

    @property
    def bounding_radius(self) -> float:
        return math.hypot(self.width, self.height) / 2


@dataclass(frozen=True, slots=True)
class Polygon:
    """A simple polygon by its vertices in the field's frame (not relative to the position)."""

    points: tuple[Point, ...]
    kind: str = field(default="polygon", init=False)

    @property
    def centroid(self) -> Point:
        return shapes.centroid(np.asarray(self.points, dtype=float))

    @property
    def bounding_radius(self) -> float:
        c = np.asarray(self.centroid)
        return float(np.max(np.linalg.norm(np.asarray(self.points, dtype=float) - c, axis=1)))


#: Every obstacle shape.
Shape = Circle | Box | Polygon


@dataclass(frozen=True, slots=True)
class Motion:
    """Visit ``waypoints`` in order at ``speed`` m/s; with ``loop``, return and start again."""

    waypoints: tuple[Point, ...]
    speed: float
    loop: bool


@dataclass(frozen=True, slots=True)
class Obstacle:
    id: str
    shape: Shape
    position: Point
    priority: int | None = None
    motion: Motion | None = None
    where: Position | None = field(default=None, compare=False, repr=False)

    @property
    def radius(self) -> float:
        """Radius of a circle around the obstacle, centred on its position (for a circle, the
        thesis' size measure; for other shapes only a bound)."""
        return self.shape.bounding_radius

    def geometry(self) -> shapes.Shape:
        """The obstacle where it starts, as :mod:`runespace.shapes` geometry."""
        x, y = self.position
        if isinstance(self.shape, Circle):
            return shapes.Circle(x, y, self.shape.radius)
        if isinstance(self.shape, Box):
            return shapes.Box(x, y, self.shape.width, self.shape.height, self.shape.angle_deg)
        return shapes.Polygon(self.shape.points)


@dataclass(frozen=True, slots=True)
class Planner:
    """Chapter 3's parameters; YAML ``K`` and ``D_max`` are ``k`` and ``d_max`` here."""

    algorithm: int
    k: int
    d_min: float
    d_max: float
    l: float  # noqa: E741 - the thesis' name
    t: float


@dataclass(frozen=True, slots=True)
class Sensors:
    visual_range: float
    neighbour_timeout_s: float


@dataclass(frozen=True)
class Scenario:
    """One resolved scenario; robots and obstacles in file order, generated ones after."""

    name: str
    environment: Environment
    robots: tuple[Robot, ...]
    obstacles: tuple[Obstacle, ...]
    planner: Planner
    sensors: Sensors
    step_ms: int
    time_limit_s: float
    mode: str
    on_arrival: str
    seed: int
    description: str = ""
    file: str = field(default="<string>", compare=False)

    @property
    def robot_ids(self) -> tuple[str, ...]:
        return tuple(r.id for r in self.robots)

    def robot(self, robot_id: str) -> Robot:
        """The robot called ``robot_id``; raises KeyError."""
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise KeyError(robot_id)

    @property
    def step_s(self) -> float:
        return self.step_ms / 1000.0
