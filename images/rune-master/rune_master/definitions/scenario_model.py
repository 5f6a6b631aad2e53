"""The resolved scenario: frozen domain objects with every default and preset filled in.

This is what the master, the Map Manager, the robots and the channel model consume. Nothing in
here is optional-because-unresolved: the environment carries concrete α, σ and radio settings,
random placement has become concrete robots and obstacles, and every robot has its own radius,
speed and priority. Coordinates are metres in the field's frame; times are seconds unless a name
says ``_ms``.

Obstacle shapes are a union (:data:`Shape`); only :class:`Circle` exists so far, and code that
needs a size uses ``bounding_radius`` so that later shapes slot in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from rune_master.definitions.errors import Position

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


#: Every obstacle shape (issue 10 adds boxes and polygons here).
Shape = Circle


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
        """Radius of the smallest circle around the obstacle (the thesis' size measure)."""
        return self.shape.bounding_radius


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
