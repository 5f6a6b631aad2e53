"""The wire between a space and the master: barrier arrival, release, and stop.

RUNE kept every space in lock-step; here a space holds one WebSocket to the master's
``/v1/spaces/barrier`` endpoint for the whole run (a persistent channel is what makes a barrier
round of a few milliseconds possible with 100+ spaces; a new HTTP request per step costs tens of
milliseconds: docs/design.md, "The barrier"). One JSON object per message, defined here once:

    space  → master   Arrive(step=k, report=...)     "I have finished step k−1, here is my report"
    master → space    Release(step=k, t=t_k, ...)    "the world is at t_k; do step k"
    master → space    Stop(reason=...)               "the experiment is over (or you were failed)"

Step k covers emulated time [t_k, t_k + Δ). Barrier 0 is the first arrival after a space has
initialised. The Map Manager's report is the ground truth the master turns into ΔQ.

Both sides state the protocol's version (:data:`PROTOCOL_VERSION`) when a space first connects:
the space in a ``Rune-Protocol`` header on its configuration request and on its WebSocket
handshake, the master in the same header on every answer and in :class:`SpaceConfig`. A space
that states another version (or none) is refused with both versions named and is out of the run
(docs/spaces.md, the public contract).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field
from pydantic_core import from_json

Point = tuple[float, float]


#: The version of the space protocol (docs/spaces.md) this side speaks. A change a space of the
#: previous version could misread is a new version; the master speaks exactly one.
PROTOCOL_VERSION = 1
#: The HTTP header in which each side states its version when a space connects.
PROTOCOL_HEADER = "Rune-Protocol"


class ProtocolMismatch(Exception):
    """The other side speaks another version of the space protocol (or states none)."""

    def __init__(self, space: int | None, master: int | None, detail: str = "") -> None:
        self.space, self.master = space, master
        said = (f"the space speaks space protocol {_named(space)}, the master "
                f"{_named(master)}")
        super().__init__(f"{said}: {detail}" if detail else said)


def _named(version: int | None) -> str:
    return "(none stated)" if version is None else str(version)


def stated_version(header: str | None) -> int | None:
    """The version a ``Rune-Protocol`` header states; None for none, or one that is no
    non-negative decimal integer (as good as none: it cannot match)."""
    if header is None:
        return None
    text = header.strip()
    return int(text) if text.isascii() and text.isdigit() and len(text) <= 9 else None


def version_problem(header: str | None) -> str | None:
    """Why a space whose ``Rune-Protocol`` header is ``header`` cannot take part (the master's
    side of the check); None when it speaks :data:`PROTOCOL_VERSION`."""
    stated = stated_version(header)
    if stated == PROTOCOL_VERSION:
        return None
    what = f"{header.strip()[:16]!r}" if header is not None and stated is None else \
        _named(stated)
    return (f"speaks space protocol {what}; the master speaks {PROTOCOL_VERSION} "
            f"(header {PROTOCOL_HEADER})")


#: The largest barrier message either side accepts (a Map Manager's report at 100+ robots is
#: tens of kB).
MAX_MESSAGE = 2**24


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class WorldReport(_Message):
    """What the Map Manager knows at t_k: every robot's position and velocity, and news."""

    kind: Literal["world"] = "world"
    positions: dict[str, Point]
    velocities: dict[str, Point] = Field(default_factory=dict)
    arrived: list[str] = Field(default_factory=list, description="robots at their destination")
    collisions: int = Field(0, ge=0, description="collisions detected so far")
    plans: dict[str, list[tuple[float, float, float]]] = Field(
        default_factory=dict, description="[t, x, y] waypoints of each robot whose trajectory "
        "changed in the step (what the master's live view draws)")
    faulty: dict[str, str] = Field(
        default_factory=dict, description="robots found breaking the protocol in the step, "
        "with what they sent, what was expected and at which step: the master puts them out "
        "of the run")


#: What a space hands the master at a barrier: the Map Manager its world; a robot nothing (its
#: state reaches the master through the Map Manager, which knows where it really is).
Report = WorldReport


class Arrive(_Message):
    type: Literal["arrive"] = "arrive"
    step: int = Field(ge=0)
    report: Report | None = None


def encode_arrive(step: int, report: Report | None = None) -> bytes:
    """``Arrive(step, report)`` as its JSON, without building the model first.

    The space's side of every step; the master validates what it receives with :class:`Arrive`
    (a unit test holds the two together).
    """
    if step < 0:
        raise ValueError(f"barrier step must be ≥ 0, not {step}")
    body = report.model_dump_json().encode() if report is not None else b"null"
    return b'{"type":"arrive","step":%d,"report":%s}' % (step, body)


# The master's messages to a space are small, trusted and sent every step to every space: plain
# frozen dataclasses, decoded as plain JSON. Built as pydantic models they were most of a
# space's barrier cost at 100+ spaces on two cores (make bench-barrier).
@dataclass(frozen=True, slots=True)
class Release:
    """"The world is at t_k; do step k." Step k covers emulated time [t, t + step_s)."""

    step: int
    t: float  # emulated time t_k in seconds
    step_s: float  # emulated length of a step, Δ
    #: for the Map Manager only: the ordered robot pairs connected at t_k
    connected: list[tuple[str, str]] | None = None
    #: for the Map Manager only: the robots that are out of the run (failed or killed), as of
    #: t_k; the Map Manager stops them where they are (they stay in its world as obstacles)
    out: list[str] | None = None
    type: ClassVar[str] = "release"

    def __post_init__(self) -> None:
        if self.step < 0 or self.t < 0 or self.step_s <= 0:
            raise ValueError(f"invalid release: step {self.step}, t {self.t}, Δ {self.step_s}")

    def to_json(self) -> bytes:
        return json.dumps({"type": self.type, "step": self.step, "t": self.t,
                           "step_s": self.step_s, "connected": self.connected,
                           "out": self.out}).encode()


@dataclass(frozen=True, slots=True)
class Stop:
    """"The experiment is over (or you were failed)."""

    reason: str
    type: ClassVar[str] = "stop"

    def to_json(self) -> bytes:
        return json.dumps({"type": self.type, "reason": self.reason}).encode()


ToMaster = Arrive
ToSpace = Release | Stop


def decode_to_space(data: bytes | str) -> ToSpace:
    """A Release or a Stop from its JSON; ``ValueError`` for anything else. (pydantic-core's
    parser: one call into compiled code, where ``json.loads`` of bytes first runs the json
    module's Python to detect the encoding; a fifth of this, hot, and more cold.)"""
    try:
        d = from_json(data)
        if d["type"] == "release":
            connected, out = d.get("connected"), d.get("out")  # either missing: None
            return Release(int(d["step"]), float(d["t"]), float(d["step_s"]),
                           None if connected is None else [(a, b) for a, b in connected],
                           None if out is None else [str(r) for r in out])
        if d["type"] == "stop":
            return Stop(str(d["reason"]))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"malformed message from the master: {e}") from None
    raise ValueError(f"not a message to a space: {d.get('type')!r}")


class SpaceAddress(_Message):
    """Where a space can be reached: management network always, experiment network for robots."""

    name: str
    kind: str
    management_ip: str
    experiment_ip: str | None = None


class SpaceConfig(_Message):
    """What the master tells a space at start (``GET /v1/spaces/self``)."""

    protocol: int = Field(PROTOCOL_VERSION, description="the space protocol the master speaks")
    experiment: str
    space: str
    kind: str
    step_s: float = Field(gt=0)
    barrier_s: float | None = Field(None, gt=0, description="a space that has not arrived "
                                    "this long after a release is failed")
    first_barrier_s: float | None = Field(None, gt=0, description="the same for barrier 0, "
                                          "counted from the start of the run")
    directory: list[SpaceAddress]
    scenario: dict = Field(description="the resolved scenario, as the master loaded it")
