"""What ``rune view`` accepts from a results folder: one pydantic model per thing it reads.

A results folder is input from anywhere (copied, shared, edited by hand, made to fool the view),
so the replay reads nothing it has not checked here first. The models are strict (a ``"1"`` is
not a number, a ``1`` not a boolean), every number is finite (``NaN`` and ``Infinity`` are
errors: a position or a time the view cannot draw is a broken log, not something to guess at),
and every magnitude is bounded, so that nothing downstream overflows: centimetres fit ``int32``,
steps fit the index, the robots' pairs fit memory. Fields the replay does not read are ignored,
whatever they hold.

* ``run.json``: :class:`RunFile`; ``scenario.json``: :class:`ScenarioFile` (the wire form of
  :class:`runespace.scenario.Scenario`, whose own decoder checks nothing);
* the master's ``master.jsonl``: :data:`MASTER_STEP` (one a step), :data:`MASTER_EVENT` (the
  run's state, its faults, a space out, the watched pair);
* the Map Manager's log: :data:`WORLD_EVENT` (arrivals, robots out, collisions);
* a robot's log: :data:`ROBOT_STEP` (its position and state at a step);
* the master's ``plans.jsonl``: :data:`PLAN_LINE` (the planned trajectories that changed).

Names that become paths (the experiment, the Map Manager, the robots) follow the RUNE
definition's rule for a space's name (:data:`rune_master.definitions.rune.NAME`): never a ``/``,
never ``.`` or ``..``.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter

from rune_master.definitions.rune import MAX_SPACES, NAME

#: The largest step number (the frame index is a signed 32-bit number in the page).
MAX_STEP = 2**31 - 1
#: Coordinates within this many metres of the origin: 1,000 km, in centimetres well inside int32.
MAX_COORD_M = 1e6
#: Emulated time, seconds (31 years), and wall time (a Unix time before the year 5138).
MAX_T_S = 1e9
MAX_WALL_S = 1e11
#: A robot or obstacle's size, a speed, and the ΔQ fields' ranges (as rune_master.step.faults
#: has them).
MAX_SIZE_M = 1e4
MAX_DELAY_MS = 6e4
MAX_BANDWIDTH_BPS = 1e12


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, allow_inf_nan=False, extra="ignore", frozen=True)


def _space_name(name: str) -> str:
    if not NAME.fullmatch(name):
        raise ValueError(f"not a space's name ({NAME.pattern}): rune view reads nothing "
                         "outside the folder")
    return name


SpaceName = Annotated[str, AfterValidator(_space_name)]
Text = Annotated[str, Field(max_length=10_000)]
Coord = Annotated[float, Field(ge=-MAX_COORD_M, le=MAX_COORD_M)]
Point = Annotated[list[Coord], Field(min_length=2, max_length=2)]
Size = Annotated[float, Field(gt=0, le=MAX_SIZE_M)]
Step = Annotated[int, Field(ge=0, le=MAX_STEP)]
Count = Annotated[int, Field(ge=0, le=MAX_STEP)]
Finite = Annotated[float, Field(ge=-1e12, le=1e12)]
Loss = Annotated[float, Field(ge=0, le=1)]
Delay = Annotated[float, Field(ge=0, le=MAX_DELAY_MS)]
Bandwidth = Annotated[float, Field(ge=0, le=MAX_BANDWIDTH_BPS)]


# -- run.json and scenario.json ---------------------------------------------------------------
class RunFile(_Strict):
    """``run.json``: which experiment's logs to read, and what the page shows of the run."""

    experiment: SpaceName
    map_manager: SpaceName | None = None
    state: Text | None = None
    why: Text | None = None
    mode: Text | None = None
    #: where the scenario came from (runs before scenario.json): named in an error only, never
    #: read, since it is outside the folder
    scenario_file: Text | None = None


class RadioDoc(_Strict):
    pt_dbm: Annotated[float, Field(ge=-100, le=100)]
    antenna_gain_dbi: Annotated[float, Field(ge=-100, le=100)]
    adapter: Text
    standard: Text
    channel: Annotated[int, Field(ge=0, le=1000)]
    packet_size: Annotated[int, Field(ge=1, le=65_535)]
    internal_delay_ms: Delay


class EnvironmentDoc(_Strict):
    preset: Text | None
    alpha: Annotated[float, Field(ge=0, le=20)]
    sigma: Annotated[float, Field(ge=0, le=100)]
    wall_db: Annotated[float, Field(ge=0, le=1000)]
    noise_dbm: Annotated[float, Field(ge=-300, le=100)]
    radio: RadioDoc
    interference: bool = True


class RobotDoc(_Strict):
    id: SpaceName
    priority: Annotated[int, Field(ge=-MAX_STEP, le=MAX_STEP)]
    radius: Size
    source: Point
    destination: Point
    max_velocity: Annotated[float, Field(ge=0, le=MAX_SIZE_M)]


class CircleDoc(_Strict):
    kind: Literal["circle"]
    radius: Size


class BoxDoc(_Strict):
    kind: Literal["box"]
    width: Size
    height: Size
    angle_deg: Finite


class PolygonDoc(_Strict):
    kind: Literal["polygon"]
    points: Annotated[list[Point], Field(min_length=3)]


class MotionDoc(_Strict):
    waypoints: Annotated[list[Point], Field(min_length=1)]
    speed: Annotated[float, Field(gt=0, le=MAX_SIZE_M)]  # 0 would never get anywhere (÷0)
    loop: bool


class ObstacleDoc(_Strict):
    id: Text
    shape: Annotated[CircleDoc | BoxDoc | PolygonDoc, Field(discriminator="kind")]
    position: Point
    priority: Annotated[int, Field(ge=-MAX_STEP, le=MAX_STEP)] | None = None
    motion: MotionDoc | None = None


#: The planner's settings, which the view does not use: whatever they hold is a bounded value.
PlannerDoc = Annotated[dict[Annotated[str, Field(max_length=32)], Finite | Text],
                       Field(max_length=32)]


class SensorsDoc(_Strict):
    visual_range: Annotated[float, Field(ge=0, le=MAX_COORD_M)]
    neighbour_timeout_s: Annotated[float, Field(ge=0, le=MAX_T_S)]


class ScenarioFile(_Strict):
    """``scenario.json``, the resolved scenario as ``Scenario.to_json`` wrote it."""

    name: Text
    environment: EnvironmentDoc
    robots: Annotated[list[RobotDoc], Field(max_length=MAX_SPACES)]
    obstacles: list[ObstacleDoc]
    planner: PlannerDoc
    sensors: SensorsDoc
    step_ms: Annotated[int, Field(ge=1, le=3_600_000)]
    time_limit_s: Annotated[float, Field(ge=0, le=MAX_T_S)]
    mode: Text
    on_arrival: Text
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)]  # numpy seeds are non-negative
    description: Text = ""


# -- the master's log ---------------------------------------------------------------------------
class WatchedLink(_Strict):
    """The watched pair's ΔQ as the master applied it at a step (the page prints the fields)."""

    loss: Loss
    delay_ms: Delay
    jitter_ms: Delay
    bandwidth_bps: Bandwidth
    linked: bool | None = None


class MasterStep(_Strict):
    event: Literal["step"]
    step: Step
    t: Annotated[float, Field(ge=0, le=MAX_T_S)] = 0.0
    wall: Annotated[float, Field(ge=0, le=MAX_WALL_S)] | None = None
    overrun: bool = False
    late: Count = 0
    live: Count | None = None
    arrived: Count | None = None
    link: WatchedLink | None = None


class StateEvent(_Strict):
    event: Literal["state"]
    state: Annotated[str, Field(max_length=32)] | None = None


class FaultLink(_Strict):
    src: Text
    dst: Text
    loss: Loss | None = None
    delay_ms: Delay | None = None
    jitter_ms: Delay | None = None
    bandwidth_bps: Bandwidth | None = None
    both: bool | None = None


class FaultEvent(_Strict):
    """A fault's transition (``rune_master.step.faults``); the step is -1 before the first."""

    event: Literal["fault"]
    fault: Annotated[str, Field(max_length=200)] | int
    outcome: Text
    step: Annotated[int, Field(ge=-1, le=MAX_STEP)] | None = None
    kind: Text | None = None
    description: Text | None = None
    targets: Annotated[list[Text], Field(max_length=MAX_SPACES)] | None = None
    groups: Annotated[list[Annotated[list[Text], Field(max_length=MAX_SPACES)]],
                      Field(max_length=MAX_SPACES)] | None = None
    link: FaultLink | None = None


class SpaceFailed(_Strict):
    event: Literal["space_failed"]
    space: Text
    step: Step | None = None


class LinkWatch(_Strict):
    event: Literal["link_watch"]
    src: Text
    dst: Text


# -- the Map Manager's and the robots' logs ----------------------------------------------------
class Arrival(_Strict):
    event: Literal["arrival"]
    robot: Text
    step: Step


class RobotOut(_Strict):
    event: Literal["robot_out"]
    robot: Text
    step: Step


class Collision(_Strict):
    event: Literal["collision"]
    step: Step


class RobotStep(_Strict):
    event: Literal["step"]
    step: Step
    #: x, y (a third coordinate, if any, is not drawn); none: where it was
    position: Annotated[list[Coord], Field(min_length=2, max_length=3)] | None = None
    state: Annotated[str, Field(max_length=32)] | None = None


# -- the master's plans.jsonl -----------------------------------------------------------------
Waypoint = Annotated[list[Finite], Field(min_length=3, max_length=3)]  # [t, x, y]


class PlanLine(_Strict):
    """The planned trajectories that changed at a step (robot → its ``[t, x, y]`` waypoints;
    none: it has no plan now), as the Map Manager reported them."""

    step: Step
    t: Annotated[float, Field(ge=0, le=MAX_T_S)]
    plans: Annotated[dict[SpaceName, Annotated[list[Waypoint], Field(max_length=100_000)]],
                     Field(max_length=MAX_SPACES)]


#: One line of each kind; a line of another kind is not read (see :mod:`.folder`).
MASTER_STEP = TypeAdapter(MasterStep)
MASTER_EVENT: TypeAdapter[StateEvent | FaultEvent | SpaceFailed | LinkWatch] = TypeAdapter(
    Annotated[StateEvent | FaultEvent | SpaceFailed | LinkWatch, Field(discriminator="event")])
WORLD_EVENT: TypeAdapter[Arrival | RobotOut | Collision] = TypeAdapter(
    Annotated[Arrival | RobotOut | Collision, Field(discriminator="event")])
ROBOT_STEP = TypeAdapter(RobotStep)
PLAN_LINE = TypeAdapter(PlanLine)
RUN_FILE = TypeAdapter(RunFile)
SCENARIO_FILE = TypeAdapter(ScenarioFile)
