"""The wire between a space and the master: barrier arrival, release, and stop.

RUNE kept every space in lock-step; here a space holds one WebSocket to the master's
``/v1/spaces/barrier`` endpoint for the whole run (a persistent channel is what makes a barrier
round of a few milliseconds possible with 100+ spaces; a new HTTP request per step costs tens of
milliseconds, see ENVIRONMENT.md). One JSON object per message, defined here once:

    space  → master   Arrive(step=k, report=...)     "I have finished step k−1, here is my report"
    master → space    Release(step=k, t=t_k, ...)    "the world is at t_k; do step k"
    master → space    Stop(reason=...)               "the experiment is over (or you were failed)"

Step k covers emulated time [t_k, t_k + Δ). Barrier 0 is the first arrival after a space has
initialised. The Map Manager's report is the ground truth the master turns into ΔQ.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

Point = tuple[float, float]


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class WorldReport(_Message):
    """What the Map Manager knows at t_k: every robot's position and velocity, and news."""

    kind: Literal["world"] = "world"
    positions: dict[str, Point]
    velocities: dict[str, Point] = Field(default_factory=dict)
    arrived: list[str] = Field(default_factory=list, description="robots at their destination")
    collisions: int = Field(0, ge=0, description="collisions detected so far")


class RobotReport(_Message):
    """A robot's own view at t_k, for the master's status and the run's summary."""

    kind: Literal["robot"] = "robot"
    state: str = Field(description="moving, waiting, planning, arrived, ...")
    arrived: bool = False


Report = Annotated[WorldReport | RobotReport, Field(discriminator="kind")]


class Arrive(_Message):
    type: Literal["arrive"] = "arrive"
    step: int = Field(ge=0)
    report: Report | None = None


class Release(_Message):
    type: Literal["release"] = "release"
    step: int = Field(ge=0)
    t: float = Field(ge=0, description="emulated time t_k in seconds")
    step_s: float = Field(gt=0, description="emulated length of a step, Δ")
    connected: list[tuple[str, str]] | None = Field(
        None, description="for the Map Manager only: the ordered robot pairs connected at t_k")


class Stop(_Message):
    type: Literal["stop"] = "stop"
    reason: str


ToMaster = Arrive
ToSpace = Annotated[Release | Stop, Field(discriminator="type")]
to_space = TypeAdapter(ToSpace)


class SpaceAddress(_Message):
    """Where a space can be reached: management network always, experiment network for robots."""

    name: str
    kind: str
    management_ip: str
    experiment_ip: str | None = None


class SpaceConfig(_Message):
    """What the master tells a space at start (``GET /v1/spaces/self``)."""

    experiment: str
    space: str
    kind: str
    step_s: float = Field(gt=0)
    directory: list[SpaceAddress]
    scenario: dict = Field(description="the resolved scenario, as the master loaded it")
