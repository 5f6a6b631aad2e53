"""The resolved scenario: frozen domain objects with every default and preset filled in.

This is what the master, the Map Manager, the robots and the channel model consume. Nothing in
here is optional-because-unresolved: the environment carries concrete α, σ and radio settings,
random placement has become concrete robots and obstacles, and every robot has its own radius,
speed and priority. Coordinates are metres in the field's frame; times are seconds unless a name
says ``_ms``.

The master resolves a scenario file into it (``rune_master.definitions``: YAML, schema and every
default, once) and hands it to the spaces as JSON (:meth:`Scenario.to_json`); each space decodes
that once (:meth:`Scenario.from_json`), which needs every field: no space has a default of its
own to fall back on.

Obstacle shapes are a union (:data:`Shape`): :class:`Circle`, :class:`Box` (centred on the
obstacle's position, rotated) and :class:`Polygon` (absolute vertices, convex or concave; the
obstacle's position is its centroid). Code that needs a size uses ``bounding_radius``; geometry
(distances, collisions, FCL) is :mod:`runespace.shapes`'s, the one place every space shares.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from runespace import shapes

Point = tuple[float, float]


@dataclass(frozen=True, slots=True)
class Position:
    """A place in a text file; ``line`` and ``col`` count from 1 (where a definition was read)."""

    file: str
    line: int
    col: int

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.col}"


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


#: How a free-running space moves: along a trajectory the scenario fixes (its ``waypoints`` or
#: a mobility trace), or as the program inside steers it over the Map Manager's endpoint.
FIXED, STEERED = "fixed", "steered"


@dataclass(frozen=True, slots=True)
class FreeRunning:
    """A robot whose space is an unmodified program that does not join the barrier
    (module kind ``free``, docs/spaces.md#free-running-spaces): the Map Manager moves it along
    ``trajectory`` (``[t, x, y]``, emulated seconds and metres, times not decreasing; with
    ``steered`` only its first point, where it starts, until the program says otherwise),
    never faster than the robot's ``max_velocity``. ``command`` replaces the image's own
    command (None: the image's); ``environment`` is added to its environment."""

    trajectory: tuple[tuple[float, float, float], ...]
    steering: str = FIXED
    command: tuple[str, ...] | None = None
    environment: tuple[tuple[str, str], ...] = ()
    #: the mobility the trajectory came from, for a person reading the resolved scenario
    source: str = ""

    @property
    def steered(self) -> bool:
        return self.steering == STEERED


@dataclass(frozen=True, slots=True)
class Robot:
    id: str
    priority: int
    radius: float
    source: Point
    destination: Point
    max_velocity: float
    where: Position | None = field(default=None, compare=False, repr=False)
    #: None: a robot of the thesis, stepped in the barrier; else a free-running space
    free: FreeRunning | None = None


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
    """Chapter 3's parameters; YAML ``K`` and ``D_max`` are ``k`` and ``d_max`` here.

    ``setting``: ``project`` (this project's additions to the planner on) or ``thesis``
    (section 3.2 as written: ``PlannerParams.thesis()``)."""

    algorithm: int
    k: int
    d_min: float
    d_max: float
    l: float  # noqa: E741 - the thesis' name
    t: float
    setting: str = "project"


@dataclass(frozen=True, slots=True)
class Sensors:
    visual_range: float
    neighbour_timeout_s: float


@dataclass(frozen=True)
class Flow:
    """A watched application flow: ``source`` probes ``destination`` once a step over the
    experiment network (relayed when routing runs), so the results can show its hops,
    delivery and delay over emulated time."""

    source: str
    destination: str

    @property
    def name(self) -> str:
        return f"{self.source}>{self.destination}"


#: The sender-side shaper (the thesis' dummynet pipes): unicast only, per end pair.
PER_SENDER = "per_sender"
#: The per-receiver medium: every frame per receiver and per hop (``channel.shaper.medium``).
PER_RECEIVER = "per_receiver"


@dataclass(frozen=True)
class Network:
    """How the experiment network behaves: which medium, which robots forward (IP forwarding
    and ``CAP_NET_ADMIN`` in their own namespace), which routing daemon they run, which flows
    are watched."""

    medium: str = PER_SENDER
    forwarding: tuple[str, ...] = ()
    routing: str = "none"
    flows: tuple[Flow, ...] = ()
    #: every robot broadcasts a hello this often (per second of emulated time; 0: never), as
    #: a routing daemon or a discovery protocol would: the per-receiver medium's load test
    hello_hz: float = 0.0

    @property
    def per_receiver(self) -> bool:
        return self.medium == PER_RECEIVER


#: A capture's taps: what a robot sent, before any shaping; what was delivered to it, after.
CAPTURE_TAPS = {"both": ("sent", "delivered"), "sent": ("sent",), "delivered": ("delivered",)}


@dataclass(frozen=True)
class Capture:
    """Which robots' packets on the experiment network are kept (docs/capture.md): their
    taps, and how many bytes of each packet."""

    spaces: tuple[str, ...]
    taps: tuple[str, ...] = CAPTURE_TAPS["both"]
    snaplen: int = 256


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
    network: Network = Network()
    capture: Capture | None = None  # none: nothing is captured, and that costs nothing
    file: str = field(default="<string>", compare=False)

    @property
    def robot_ids(self) -> tuple[str, ...]:
        return tuple(r.id for r in self.robots)

    @property
    def free_ids(self) -> tuple[str, ...]:
        """The free-running robots (their spaces keep no barrier)."""
        return tuple(r.id for r in self.robots if r.free is not None)

    def robot(self, robot_id: str) -> Robot:
        """The robot called ``robot_id``; raises KeyError."""
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise KeyError(robot_id)

    @property
    def step_s(self) -> float:
        return self.step_ms / 1000.0

    # -- the wire form: what the spaces get, and what results folders keep ------------------
    def to_json(self) -> dict[str, Any]:
        """Plain JSON (tuples as lists); file positions are left out: they are the master's."""
        return _plain(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Scenario:
        """The inverse of :meth:`to_json`; a missing field is a ``KeyError`` naming it."""
        env, radio = d["environment"], d["environment"]["radio"]
        return cls(
            name=d["name"],
            environment=Environment(
                preset=env["preset"], alpha=env["alpha"], sigma=env["sigma"],
                wall_db=env["wall_db"], noise_dbm=env["noise_dbm"],
                radio=Radio(**{f.name: radio[f.name] for f in dataclasses.fields(Radio)}),
                interference=env["interference"]),
            robots=tuple(Robot(r["id"], r["priority"], r["radius"], _point(r["source"]),
                               _point(r["destination"]), r["max_velocity"],
                               free=_free(r.get("free")))
                         for r in d["robots"]),
            obstacles=tuple(_obstacle(o) for o in d["obstacles"]),
            planner=Planner(**{f.name: d["planner"][f.name] for f in dataclasses.fields(Planner)}),
            sensors=Sensors(**{f.name: d["sensors"][f.name] for f in dataclasses.fields(Sensors)}),
            step_ms=d["step_ms"], time_limit_s=d["time_limit_s"], mode=d["mode"],
            on_arrival=d["on_arrival"], seed=d["seed"], description=d["description"],
            network=_network(d.get("network")))


_NOT_ON_THE_WIRE = ("where", "file")


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                if f.name not in _NOT_ON_THE_WIRE}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _network(d: dict[str, Any] | None) -> Network:
    if d is None:  # a results folder written before the network section
        return Network()
    return Network(medium=d["medium"], forwarding=tuple(d["forwarding"]), routing=d["routing"],
                   flows=tuple(Flow(f["source"], f["destination"]) for f in d["flows"]),
                   hello_hz=float(d.get("hello_hz", 0.0)))


def _free(d: dict[str, Any] | None) -> FreeRunning | None:
    if d is None:
        return None
    return FreeRunning(
        trajectory=tuple((float(t), float(x), float(y)) for t, x, y in d["trajectory"]),
        steering=d["steering"],
        command=None if d["command"] is None else tuple(d["command"]),
        environment=tuple((str(k), str(v)) for k, v in d["environment"]), source=d["source"])


def _point(xy: Any) -> Point:
    return (float(xy[0]), float(xy[1]))


def _shape(d: dict[str, Any]) -> Shape:
    kind = d["kind"]
    if kind == "circle":
        return Circle(d["radius"])
    if kind == "box":
        return Box(d["width"], d["height"], d["angle_deg"])
    if kind == "polygon":
        return Polygon(tuple(_point(p) for p in d["points"]))
    raise ValueError(f"unknown obstacle shape {kind!r}")


def _obstacle(d: dict[str, Any]) -> Obstacle:
    m = d["motion"]
    motion = None if m is None else Motion(tuple(_point(w) for w in m["waypoints"]),
                                           m["speed"], m["loop"])
    return Obstacle(d["id"], _shape(d["shape"]), _point(d["position"]), d["priority"], motion)
