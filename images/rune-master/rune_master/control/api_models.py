"""Request and response bodies of the control API; they double as its OpenAPI document."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from channel.deltaq import DeltaQ
from rune_master.definitions.files import MAX_INPUT_BYTES


class _Body(BaseModel):
    # no NaN or infinity: JSON has neither, and a range check is no check on a NaN
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


#: A path's longest text (Linux's PATH_MAX).
MAX_PATH = 4096


class ExperimentCreate(_Body):
    """A scenario and a RUNE definition, each as inline text, or as a path on the master's host
    below the folders it reads experiments from (``rune serve --inputs DIR``; none by
    default)."""

    scenario: str | None = Field(None, max_length=MAX_PATH,
                                 description="path to a scenario YAML file, below an input "
                                 "folder of the master")
    scenario_text: str | None = Field(None, max_length=MAX_INPUT_BYTES,
                                      description="the scenario YAML itself")
    definition: str | None = Field(None, max_length=MAX_PATH,
                                   description="path to a RUNE definition file, below an "
                                   "input folder of the master")
    definition_text: str | None = Field(None, max_length=MAX_INPUT_BYTES,
                                        description="the RUNE definition itself")
    mode: Literal["realtime", "fast"] | None = Field(None, description="overrides the scenario")
    algorithm: Literal[1, 2] | None = Field(None, description="overrides the planner algorithm")
    planner_setting: Literal["project", "thesis"] | None = Field(
        None, description="overrides the planner setting (thesis: section 3.2 as written)")
    seed: int | None = Field(None, ge=0, le=2**63 - 1, description="overrides the run's root seed "
                             "(shadowing, planner); a random layout keeps its own seed")
    shaper: str = Field("auto", pattern=r"^[a-z0-9_-]{1,32}$",
                        description="shaper backend: auto (probe the kernel) or a name")
    profile: list[str] = Field(default_factory=list, max_length=64,
                               description="spaces whose step loop runs "
                               "under Python's cProfile: each leaves <space>.prof (pstats) "
                               "beside its log in the run's logs")
    mcap: bool = Field(False, description="write the run as MCAP (run.mcap, Foxglove's "
                       "schemas) into its results folder once it is over (docs/foxglove.md)")
    foxglove_port: int | None = Field(
        None, ge=1024, le=65_535, description="serve the running experiment over Foxglove's "
        "WebSocket protocol on 127.0.0.1:PORT (no token: localhost and read-only)")
    capture: list[Annotated[str, Field(min_length=1, max_length=64)]] | None = Field(
        None, max_length=256, description="capture these robots (ids, [lo-hi] ranges or "
        "globs, as in CONDUITs) on both taps into capture.pcapng; overrides the scenario's "
        "capture: section (docs/capture.md)")

    @model_validator(mode="after")
    def _one_of_each(self) -> ExperimentCreate:
        for name in ("scenario", "definition"):
            given = [v for v in (getattr(self, name), getattr(self, f"{name}_text")) if v]
            if len(given) != 1:
                raise ValueError(f"give exactly one of {name} and {name}_text")
        return self


class ExperimentCreated(BaseModel):
    id: str


class SpaceStatus(BaseModel):
    name: str
    kind: str
    state: Literal["live", "failed"]
    why: str | None = None


class ExperimentStatus(BaseModel):
    id: str
    state: str
    why: str | None = Field(description="why it stopped or failed, in one line")
    step: int
    emulated_s: float
    mode: str
    overruns: int
    shaper_backend: str | None
    robots_arrived: int
    spaces: list[SpaceStatus]
    results: str = Field(description="the run's results folder (run.json, logs, summary)")
    foxglove_port: int | None = Field(None, description="the live Foxglove server's port on "
                                      "127.0.0.1, while the run has one")
    leftovers: list[str] = Field(default_factory=list,
                                 description="what teardown could not remove, one line each")
    faults_in_force: list[str] = Field(default_factory=list,
                                       description="the faults applied and not healed, one "
                                       "line each (GET …/faults has them all)")


class LinkQuality(_Body):
    """ΔQ of one ordered pair (loss is a probability, 0..1)."""

    loss: float = Field(ge=0, le=1)
    delay_ms: float = Field(ge=0, le=60_000)
    jitter_ms: float = Field(0, ge=0, le=60_000)
    bandwidth_bps: float = Field(ge=0, le=1e11)

    def delta_q(self) -> DeltaQ:
        return DeltaQ(self.loss, self.delay_ms, self.jitter_ms, self.bandwidth_bps)

    @classmethod
    def of(cls, dq: DeltaQ) -> LinkQuality:
        return cls(loss=dq.loss, delay_ms=dq.delay_ms, jitter_ms=dq.jitter_ms,
                   bandwidth_bps=dq.bandwidth_bps)


class Link(BaseModel):
    src: str
    dst: str
    quality: LinkQuality
    overridden: bool


class Problem(BaseModel):
    detail: str


class FaultStatus(BaseModel):
    """One fault of the journal (``faults.jsonl`` has each transition as it happened)."""

    id: str = Field(description="'3': the scenario's third fault; '3.2': its 2nd repetition; "
                    "'api1': posted")
    kind: Literal["kill", "pause", "partition", "isolate", "link"]
    description: str
    planned_step: int
    for_s: float | None
    targets: list[str] = Field(description="the spaces it acts on (drawn, for a random one)")
    groups: list[list[str]] | None = Field(None, description="a partition's sides")
    link: dict | None = None
    outcome: Literal["planned", "applied", "healing", "healed", "skipped", "failed"]
    applied_step: int | None
    applied_wall: float | None = Field(description="UNIX time it was applied")
    healed_step: int | None
    why: str | None = Field(description="why it was skipped or failed, or how it healed")
    where: str = Field(description="FILE:LINE:COL of its item, or 'api'")
