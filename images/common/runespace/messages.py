"""The messages of the thesis' chapter 5 (Tables 5.1–5.4), each defined once, with validation.

Three streams (Figure 4.4 and section 5.1):

* **Map Manager → robot**, management network: :class:`Settings` once at init (Table 5.4, as in
  the thesis' Initialize phase), then one :class:`HardwareFrame` per step. A frame carries the
  step's :class:`MapManagerMessage` s (Table 5.1: detect/disappear neighbourhood, detect obstacle,
  management) and the robot's GPS fix, and it is sent even when it holds no message, so that the
  robot knows the Map Manager has finished sensing for step k.
* **robot → Map Manager**, management network: :class:`Hello` at connect, then one
  :class:`RobotManagementMessage` per step (Table 5.2). It carries the trajectory only when it
  changed; it always carries the step, because it is also the Map Manager's sign that the robot
  has finished step k and the Map Manager may move the world to t_{k+1}.
* **robot → robot**, experiment network (UDP, shaped by the emulated WLAN):
  :class:`RobotApplicationMessage` (Table 5.3), with a sequence number per receiver so that a
  receiver can count what the channel lost.

Transport. Management traffic is newline-delimited JSON over one TCP connection per robot to the
Map Manager (:data:`MANAGEMENT_PORT`): the management network is unshaped and must not lose a
hardware message (a lost detect-obstacle would be a broken sensor, not an emulated radio), TCP
keeps the order that the per-step handshake needs, and a line is its own frame, so one corrupted
line is dropped without losing the stream. Application traffic is one UDP datagram per message
(:data:`APPLICATION_PORT`), so the loss and delay that tc applies are the loss and delay the
robots see.

Extensions to the tables, kept small: an object's ``radius`` travels with its trajectory (a
robot cannot avoid a disc it does not know the size of), and an obstacle that is not a disc
(a wall, a desk) also carries its ``shape`` (:class:`ShapeMessage`); ``event`` names what a
*management* message reports (``arrived``, ``collision``); an application message says whether
its sender ``leaves`` at the end of its trajectory (it arrives and docks) or stays there (a robot
waiting for a path stands at its one waypoint for as long as it waits).

Both ends state the protocol version (:data:`runespace.protocol.PROTOCOL_VERSION`) when a robot
connects: the robot in its :class:`Hello`, the Map Manager in the :class:`Settings` it answers
with. The Map Manager answers a hello of another version (or none) by closing the connection,
the versions named in its log.

Every decoder returns ``(message, None)`` or ``(None, reason)``: a malformed or unexpected
message is the caller's to log and drop, never an exception that could stop a space.
"""

from __future__ import annotations

import ipaddress
import itertools
from typing import Annotated, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    model_validator,
)

from runespace.protocol import PROTOCOL_VERSION
from runespace.shapes import polygon_problem

MANAGEMENT_PORT = 7100  # TCP, Map Manager listens on its management address
#: The Map Manager's position service for free-running spaces (docs/spaces.md), on its
#: management address: JSON over HTTP (where a steered space also posts where to go), and
#: gpsd's protocol with NMEA sentences on gpsd's own port.
POSITION_PORT = 7180
GPSD_PORT = 2947
APPLICATION_PORT = 7200  # UDP, every robot listens on its experiment address
FLOW_PORT = 7300  # UDP, a watched flow's probes (network.flows), on the experiment address
HELLO_PORT = 7301  # UDP broadcast, the robots' hellos (network.hello_hz)
MAX_MESSAGE_BYTES = 60_000  # a UDP datagram; a management line longer than this is dropped
MAX_WAYPOINTS = 1000

Point = tuple[float, float]
Waypoint = tuple[float, float, float]
SpaceId = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.\-]{1,64}$")]


def _check_waypoints(w: list[Waypoint]) -> list[Waypoint]:
    # finiteness is the models' allow_inf_nan=False; what is left is the order of the times
    if any(b[0] < a[0] for a, b in itertools.pairwise(w)):
        raise ValueError("trajectory waypoint times must not decrease")
    return w


def _check_ip(ip: str) -> str:
    ipaddress.ip_address(ip)  # raises ValueError, which pydantic reports
    return ip


Waypoints = Annotated[list[Waypoint], Field(min_length=1, max_length=MAX_WAYPOINTS),
                      AfterValidator(_check_waypoints)]
IPAddress = Annotated[str, AfterValidator(_check_ip)]


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# -- Map Manager → robot (management network) -------------------------------------------------
class Settings(_Message):
    """Table 5.4: what a robot is, sent by the Map Manager when the robot connects."""

    kind: Literal["settings"] = "settings"
    protocol: int = Field(PROTOCOL_VERSION, description="the space protocol the Map Manager "
                          "speaks")
    id: SpaceId
    radius: float = Field(gt=0)
    priority: int
    source: Point
    destination: Point
    max_velocity: float = Field(gt=0)


class ShapeMessage(_Message):
    """A static obstacle that is not a disc: a box centred on the obstacle's trajectory point
    (``width`` × ``height`` turned ``angle_deg`` counter-clockwise) or a polygon by its absolute
    vertices. ``radius`` next to it is then the radius of a circle around it."""

    kind: Literal["box", "polygon"]
    width: float | None = Field(None, gt=0)
    height: float | None = Field(None, gt=0)
    angle_deg: float = 0.0
    points: list[Point] | None = Field(None, min_length=3, max_length=256)

    @model_validator(mode="after")
    def _complete(self) -> ShapeMessage:
        if self.kind == "box" and (self.width is None or self.height is None):
            raise ValueError("a box needs its width and height")
        if self.kind == "polygon":
            problem = "a polygon needs its points" if self.points is None else \
                polygon_problem(self.points)
            if problem:
                raise ValueError(problem)
        return self


HardwareType = Literal["detect_neighbourhood", "disappear_neighbourhood", "detect_obstacle",
                       "management"]


class MapManagerMessage(_Message):
    """Table 5.1: one emulated hardware event for one robot."""

    type: HardwareType
    node: Literal["robot", "obstacle"]
    id: SpaceId
    ip: IPAddress | None = Field(None, description="the neighbour's experiment address")
    trajectory: Waypoints | None = None
    radius: float | None = Field(None, gt=0)
    shape: ShapeMessage | None = Field(None, description="detect_obstacle: a non-disc's shape")
    event: str | None = Field(None, max_length=64, description="management: what happened")

    @model_validator(mode="after")
    def _fields_of_type(self) -> MapManagerMessage:
        if self.type == "detect_neighbourhood" and self.ip is None:
            raise ValueError("detect_neighbourhood needs the neighbour's ip")
        if self.type == "detect_obstacle" and (self.trajectory is None or self.radius is None):
            raise ValueError("detect_obstacle needs the obstacle's trajectory and radius")
        return self


class HardwareFrame(_Message):
    """Everything the Map Manager has for one robot at step k (possibly nothing), and its GPS."""

    kind: Literal["hardware"] = "hardware"
    step: int = Field(ge=0)
    t: float = Field(ge=0)
    gps: Point
    messages: list[MapManagerMessage] = Field(default_factory=list)


# -- robot → Map Manager (management network) -------------------------------------------------
class Hello(_Message):
    """A robot's first line: who it is, and the space protocol it speaks."""

    kind: Literal["hello"] = "hello"
    id: SpaceId
    protocol: int | None = Field(None, description="the space protocol the robot speaks "
                                 "(missing: none stated, which the Map Manager refuses)")


class RobotManagementMessage(_Message):
    """Table 5.2: the robot's trajectory (None: unchanged); closes the robot's step ``step``."""

    kind: Literal["report"] = "report"
    id: SpaceId
    step: int = Field(ge=0)
    trajectory: Waypoints | None = None


# -- robot → robot (experiment network) -------------------------------------------------------
class RobotApplicationMessage(_Message):
    """Table 5.3: who I am, how much I matter, where I will be; ``seq`` counts per receiver."""

    kind: Literal["application"] = "application"
    id: SpaceId
    priority: int
    radius: float = Field(gt=0)
    trajectory: Waypoints
    seq: int = Field(ge=0)
    step: int = Field(ge=0)
    leaves: bool = Field(False, description="the trajectory ends at the sender's destination, "
                         "where it leaves the field; otherwise it stays at its last waypoint")
    waiting: bool = Field(False, description="the sender found no path and waits there: it "
                          "cannot give way, so every robot keeps clear of it, whatever its "
                          "priority")


ToRobot = Annotated[Settings | HardwareFrame, Field(discriminator="kind")]
ToMapManager = Annotated[Hello | RobotManagementMessage, Field(discriminator="kind")]
to_robot: TypeAdapter[Settings | HardwareFrame] = TypeAdapter(ToRobot)
to_map_manager: TypeAdapter[Hello | RobotManagementMessage] = TypeAdapter(ToMapManager)
application: TypeAdapter[RobotApplicationMessage] = TypeAdapter(RobotApplicationMessage)


def decode(adapter: TypeAdapter, data: bytes) -> tuple[object | None, str | None]:
    """``(message, None)``, or ``(None, why)`` for anything malformed; never raises."""
    if len(data) > MAX_MESSAGE_BYTES:
        return None, f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}"
    try:
        return adapter.validate_json(data), None
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "message"
        return None, f"{where}: {first.get('msg', 'invalid')} ({e.error_count()} error(s))"
    except (ValueError, UnicodeDecodeError) as e:  # defensive: anything else pydantic lets out
        return None, f"undecodable: {e}"


def encode(message: _Message) -> bytes:
    """One message as compact JSON (without a newline; management adds it)."""
    return message.model_dump_json(exclude_none=True).encode()
