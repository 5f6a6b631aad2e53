"""The scenario file's schema: pydantic v2 models that mirror the YAML one to one.

These models are the *raw* stage: they check types, ranges and the
relations inside one section, and fill the defaults the thesis gives (Table 6.3: radius 1.0 m,
0.5 m/s, visual sensor 10 m, step 250 ms). :mod:`.scenario` resolves them into the frozen domain
objects the testbed uses (presets filled in, random placement expanded, ids cross-checked).

Field names are the YAML keys, in the thesis' words (``K``, ``d_min``, ``D_max``, ``l``, ``t`` of
chapter 3; ``alpha``/``sigma`` of Table 6.1). Unknown keys are errors, so a typo never passes
silently. Obstacles carry a ``shape`` discriminator (default ``circle``): ``circle``, ``box``
(centre, width, height, rotation) or ``polygon`` (vertices, convex or concave; checked by
:func:`runespace.shapes.polygon_problem`). Boxes and polygons are static: only circles move.
:func:`scenario_json_schema` publishes the JSON schema for editors and other tools.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    field_validator,
    model_validator,
)

from rune_master.definitions.faults import FaultModel
from runespace.shapes import polygon_problem

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Point = tuple[Finite, Finite]
Id = Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_.-]{0,62}$")]
#: A scenario's name is the first part of its results folder's: no separator, no leading dot.
NAME_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,62}$"
#: Most robots and obstacles a file may list (the RUNE file defines at most 1024 spaces).
MAX_ROBOTS = 1024
MAX_OBSTACLES = 4096

#: Receiver adapters of QOMET and the 802.11 standards each supports (docs/qomet-model.md §2).
ADAPTER_STANDARDS: dict[str, tuple[str, ...]] = {
    "orinoco": ("b",),
    "dei80211mr": ("b",),
    "cisco_340": ("b",),
    "cisco_abg": ("a", "b", "g"),
}
#: Obstacle shapes the schema knows; the first is the default.
SHAPES: tuple[str, ...] = ("circle", "box", "polygon")
#: Most vertices a polygon may have (a floor plan's pillar or desk has a handful).
MAX_VERTICES = 256


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RadioModel(_Section):
    """WLAN card settings (QOMET's): transmit power, antenna gain, adapter, 802.11 standard."""

    pt_dbm: Finite | None = Field(None, description="transmit power; default: preset's, else 20")
    antenna_gain_dbi: Finite = Field(0.0, description="antenna gain, at both ends")
    adapter: Literal["orinoco", "dei80211mr", "cisco_340", "cisco_abg"] = "cisco_abg"
    standard: Literal["a", "b", "g"] = "b"
    channel: int = Field(1, ge=1, le=196)
    packet_size: int = Field(1024, ge=1, le=65507, description="IP packet size in bytes")
    internal_delay_ms: NonNegative = 0.0

    @model_validator(mode="after")
    def _adapter_speaks_standard(self) -> RadioModel:
        standards = ADAPTER_STANDARDS[self.adapter]
        if self.standard not in standards:
            raise ValueError(f"adapter {self.adapter} supports 802.11{'/'.join(standards)} only, "
                             f"not 802.11{self.standard}")
        if self.standard in "bg" and self.channel > 14:
            raise ValueError(f"802.11{self.standard} channels are 1-14, not {self.channel}")
        return self


class EnvironmentModel(_Section):
    """A preset (``indoor``/``outdoor`` of Table 6.1) or an explicit α/σ; fields override it."""

    preset: Literal["indoor", "outdoor"] | None = None
    alpha: Positive | None = Field(None, description="path-loss exponent α")
    sigma: NonNegative | None = Field(None, description="shadowing standard deviation σ (dB)")
    wall_db: NonNegative = Field(0.0, description="wall attenuation W")
    noise_dbm: Finite = -100.0
    interference: bool = Field(True, description="QOMET's interference from every other "
                               "station (on, as in QOMET); off for large dense fleets")
    radio: RadioModel = RadioModel()

    @model_validator(mode="after")
    def _preset_or_alpha(self) -> EnvironmentModel:
        if self.preset is None and self.alpha is None:
            raise ValueError("give a preset (indoor or outdoor) or alpha (and sigma)")
        return self


class RobotDefaultsModel(_Section):
    """Values every robot gets unless it says otherwise (Table 6.3)."""

    radius: Positive = 1.0
    max_velocity: Positive = 0.5


class TraceModel(_Section):
    """A mobility trace: a file beside the scenario file (or below its folder), or inline."""

    format: Literal["ns2", "bonnmotion"] = Field(
        description="ns2: setdest movement file; bonnmotion: .movements (t x y …, a line a "
                    "node; .gz read too)")
    file: str | None = Field(None, min_length=1, description="relative to the scenario file")
    text: str | None = Field(None, description="the trace itself (over the API: no file)")
    node: int = Field(0, ge=0, description="which node of the trace: $node_(i), or the line")
    offset: Point = Field((0.0, 0.0), description="added to every position of the trace")

    @model_validator(mode="after")
    def _one_source(self) -> TraceModel:
        if (self.file is None) == (self.text is None):
            raise ValueError("give the trace as file: or as text:, one of the two")
        return self


Waypoint = tuple[Finite, Finite] | tuple[Finite, Finite, Positive]


class FreeModel(_Section):
    """A free-running space (module kind ``free``): an unmodified program that keeps no
    barrier. It moves along ``waypoints``, a ``trace``, or as the program steers it."""

    waypoints: list[Waypoint] | None = Field(
        None, min_length=1, description="[x, y] at speed, or [x, y, speed], from the first")
    speed: Positive | None = Field(None, description="m/s to each [x, y] waypoint")
    start_s: NonNegative = Field(0.0, description="when it sets off along its waypoints")
    trace: TraceModel | None = None
    steered: bool = Field(False, description="the program posts its velocity or waypoints "
                                             "to the Map Manager (docs/spaces.md)")
    command: list[str] | None = Field(None, min_length=1,
                                      description="replaces the image's command")
    environment: dict[Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")], str] = \
        Field(default_factory=dict, description="added to the container's environment")

    @model_validator(mode="after")
    def _one_mobility(self) -> FreeModel:
        given = [k for k in ("waypoints", "trace") if getattr(self, k) is not None]
        given += ["steered"] if self.steered else []
        if len(given) != 1:
            raise ValueError("a free-running robot moves one way: give waypoints, trace or "
                             f"steered: true (got {', '.join(given) or 'none'})")
        return self


class RobotModel(_Section):
    id: Id
    priority: int | None = Field(None, description="higher plans first; lower ones avoid it "
                                 "(a free-running robot's defaults to above every other)")
    source: Point | None = Field(None, description="required, but for a free-running robot on "
                                 "waypoints or a trace (it starts where they do)")
    destination: Point | None = Field(None, description="required, but for a free-running "
                                      "robot (it has none)")
    radius: Positive | None = None
    max_velocity: Positive | None = Field(None, description="a free-running robot on waypoints "
                                          "or a trace: their top speed by default")
    free: FreeModel | None = None


class MotionModel(_Section):
    """A moving obstacle visits ``waypoints`` in order at ``speed``, from its position."""

    waypoints: list[Point] = Field(min_length=1)
    speed: Positive
    loop: bool = Field(True, description="after the last waypoint, go back and start again")


class CircleObstacleModel(_Section):
    shape: Literal["circle"] = "circle"
    id: Id
    radius: Positive
    position: Point
    priority: int | None = Field(None, description="informational: obstacles never give way")
    moving: MotionModel | None = None


class _StaticObstacle(_Section):
    priority: int | None = Field(None, description="informational: obstacles never give way")
    moving: None = Field(None, description="not allowed: boxes and polygons are static")

    @field_validator("moving", mode="before")
    @classmethod
    def _static(cls, moving: Any) -> None:
        if moving is not None:
            raise ValueError("boxes and polygons are static: only circle obstacles can move")
        return None


class BoxObstacleModel(_StaticObstacle):
    """A rectangle centred at ``position``, ``width`` along x and ``height`` along y before it
    is turned ``angle_deg`` counter-clockwise (a wall, a desk)."""

    shape: Literal["box"]
    id: Id
    position: Point = Field(description="centre of the box")
    width: Positive
    height: Positive
    angle_deg: Finite = Field(0.0, description="rotation, counter-clockwise, degrees")


class PolygonObstacleModel(_StaticObstacle):
    """A simple polygon, convex or concave, by its vertices in order (either orientation), in
    the field's frame; its position is its centroid."""

    shape: Literal["polygon"]
    id: Id
    points: list[Point] = Field(min_length=3, max_length=MAX_VERTICES,
                                description="vertices in order, absolute coordinates")

    @field_validator("points")
    @classmethod
    def _simple(cls, points: list[tuple[float, float]]) -> list[tuple[float, float]]:
        problem = polygon_problem(points)
        if problem:
            raise ValueError(problem)
        return points


def _shape_of(value: Any) -> str:
    if isinstance(value, dict):
        return str(value.get("shape", SHAPES[0]))
    return str(getattr(value, "shape", SHAPES[0]))


ObstacleModel = Annotated[
    Annotated[CircleObstacleModel, Tag("circle")]
    | Annotated[BoxObstacleModel, Tag("box")]
    | Annotated[PolygonObstacleModel, Tag("polygon")],
    Discriminator(
        _shape_of, custom_error_type="shape",
        custom_error_message=f"unknown obstacle shape; valid shapes: {', '.join(SHAPES)}",
    ),
]


class RandomModel(_Section):
    """Random placement in the square [-range/2, range/2]², drawn from ``seed``."""

    robots: int = Field(0, ge=0, le=1024)
    obstacles: int = Field(0, ge=0, le=4096)
    range: Positive = Field(description="side of the square field, metres")
    obstacle_radius: tuple[Positive, Positive] = (1.0, 2.0)
    seed: int = Field(ge=0)
    margin: NonNegative = Field(0.5, description="extra clearance beyond touching, metres")
    min_travel: NonNegative = Field(0.0, description="least source-destination distance")
    robot_prefix: str = Field("rb", pattern=r"^[A-Za-z_][A-Za-z0-9_.-]{0,40}$")
    obstacle_prefix: str = Field("obs", pattern=r"^[A-Za-z_][A-Za-z0-9_.-]{0,40}$")

    @model_validator(mode="after")
    def _radius_range(self) -> RandomModel:
        lo, hi = self.obstacle_radius
        if lo > hi:
            raise ValueError(f"obstacle_radius [{lo}, {hi}] runs backwards")
        return self


class PlannerModel(_Section):
    """Chapter 3's parameters; the thesis gives no values, these defaults are the project's."""

    algorithm: Literal[1, 2] = Field(1, description="1: Connection1 (within l), 2: Connection2")
    K: int = Field(10, ge=1, le=10000, description="samples per expansion")
    d_min: NonNegative = 0.5
    D_max: Positive = 5.0
    l: Positive = Field(  # noqa: E741 - the thesis' name
        10.0, description="Connection1 links milestones within l of the goal")
    t: Positive = Field(0.2, le=5.0, description="planning budget per call, seconds (at most "
                        "5: a robot plans inside its step, and rune plan tries 20 times)")
    setting: Literal["project", "thesis"] = Field(
        "project", description="project: this project's additions to the planner on "
        "(goal-directed expansion, shortcut, early stops); thesis: section 3.2 as written")

    @model_validator(mode="after")
    def _distances(self) -> PlannerModel:
        if self.d_min >= self.D_max:
            raise ValueError(f"d_min ({self.d_min}) must be below D_max ({self.D_max})")
        return self


class SensorsModel(_Section):
    visual_range: Positive = 10.0
    neighbour_timeout_s: NonNegative = Field(
        2.0, description="a neighbour disappears once its link has been down this long "
        "(a WLAN card's inactivity timeout; 0: the first step it is down)")


class FlowModel(_Section):
    """A watched flow: ``source`` probes ``destination`` once a step (docs/manet.md)."""

    source: Id = Field(alias="from")
    destination: Id = Field(alias="to")


class NetworkModel(_Section):
    """How the experiment network behaves (docs/manet.md)."""

    medium: Literal["per_sender", "per_receiver"] = Field(
        "per_sender", description="per_sender: the sender-side shaper, unicast only, a "
        "relayed packet shaped by its end pair (the thesis' dummynet); per_receiver: every "
        "frame (broadcast, multicast, IPv6 too) reaches each receiver with its own ΔQ, hop by "
        "hop, shaped on the bridge out of the robots' reach")
    # bounded as CONDUIT patterns are: each is matched against every robot's id
    forwarding: list[Annotated[str, Field(min_length=1, max_length=64)]] = Field(
        [], max_length=256, description="robots (ids or globs, at most 256) that forward: IP "
        "forwarding and CAP_NET_ADMIN in their own namespace; needs medium: per_receiver")
    routing: Literal["none", "babel"] = Field("none", description="babel: every forwarding "
                                              "robot runs babeld on its experiment interface "
                                              "(real time only)")
    flows: list[FlowModel] = Field([], max_length=64, description="watched flows: a probe a "
                                   "step, its hops, delivery and delay in the results")
    hello_hz: NonNegative = Field(0.0, le=50.0, description="every robot broadcasts a "
                                  "100-byte hello this often (per emulated second; 0: never); "
                                  "needs medium: per_receiver")


class CaptureModel(_Section):
    """Which robots' packets are captured (docs/capture.md)."""

    # bounded as CONDUIT patterns are: each is matched against every robot's id
    spaces: list[Annotated[str, Field(min_length=1, max_length=64)]] = Field(
        min_length=1, max_length=256, description="robots by id, [lo-hi] range or glob, as "
        "in CONDUITs")
    taps: Literal["both", "sent", "delivered"] = Field(
        "both", description="sent: what each robot sent, before any shaping; delivered: "
        "what was delivered to it, after")
    snaplen: int = Field(256, ge=64, le=65535, description="bytes kept of each packet")


class ScenarioModel(_Section):
    """One scenario file."""

    name: str | None = Field(None, pattern=NAME_PATTERN, description="names the results "
                             "folder: letters, digits, '_', '.', '-' (at most 63; no leading "
                             "dot); default: the file's folder")
    description: str | None = Field(None, max_length=4096)
    environment: EnvironmentModel
    robot_defaults: RobotDefaultsModel = RobotDefaultsModel()
    robots: list[RobotModel] = Field([], max_length=MAX_ROBOTS)
    obstacles: list[ObstacleModel] = Field([], max_length=MAX_OBSTACLES)
    random: RandomModel | None = None
    planner: PlannerModel = PlannerModel()
    sensors: SensorsModel = SensorsModel()
    step_ms: int = Field(250, ge=1, le=60000)
    time_limit_s: Positive = 600.0
    mode: Literal["realtime", "fast"] = "realtime"
    on_arrival: Literal["leave", "stay"] = "leave"
    seed: int = Field(0, ge=0, description="root seed of the run (shadowing, planner)")
    faults: list[FaultModel] = Field([], description="what breaks, and when (docs/faults.md)")
    network: NetworkModel = NetworkModel()
    capture: CaptureModel | None = Field(None, description="packets kept as pcapng in the "
                                         "results (off by default)")

    @model_validator(mode="after")
    def _has_robots(self) -> ScenarioModel:
        if not self.robots and (self.random is None or self.random.robots == 0):
            raise ValueError("a scenario needs at least one robot (robots or random.robots)")
        return self


def scenario_json_schema() -> dict[str, Any]:
    """The JSON schema of scenario files."""
    return ScenarioModel.model_json_schema()
