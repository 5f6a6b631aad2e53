"""The JSON planning problem of ``rune plan`` and its result.

Parse raw, then resolve: pydantic models mirror the JSON exactly (unknown fields are errors, so
a typo such as ``"vamx"`` is caught), then ``to_problem`` builds the planner's frozen domain
objects. Errors name the field (``robot.vmax``, ``moving_obstacles.0.trajectory``) on one line.

Problem::

    {"robot": {"radius": 1.0, "vmax": 0.5, "source": [x, y], "destination": [x, y], "t0": 0,
               "hold_after_arrival": null},
     "static_obstacles": [{"x": 0, "y": 0, "radius": 1.0},
                          {"type": "box", "x": 5, "y": 5, "width": 2, "height": 1, "angle_deg": 30},
                          {"type": "polygon", "points": [[0, 0], [2, 0], [1, 2]]}],
     "moving_obstacles": [{"radius": 1.0, "trajectory": [[t, x, y], ...],
                           "leaves_on_arrival": false}],
     "algorithm": 2, "params": {"K": 8, "d_min": 0.5, "D_max": 8, "l": 10, "t": 0.25}, "seed": 1}

Every field of ``params`` is optional and named as in ``PlannerParams`` (also ``batch``,
``goal_bias``, ``greedy``, ``time_weight``, ``wait_probability``, ``slow_probability``,
``shortcut``, ``target_ratio``, ``patience``, ``max_expansions``, ``margin``).

Result: ``{"found", "trajectory", "arrival_time", "plan_ms"}`` (plus ``paths_found``,
``milestones``, ``expansions`` and, when nothing was found, ``reason``). Exit status 0 when a
result is printed (found or not), 1 for a problem that cannot be read or is invalid.
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    PositiveFloat,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)

from robot.planner.collision import Disc, MovingDisc
from robot.planner.expansive import PlannerParams, PlanningProblem, PlanResult, plan
from robot.planner.fcl_obstacles import BoxObstacle, PolygonObstacle, StaticShape
from runespace.shapes import polygon_problem
from runespace.trajectory import Trajectory

Point = tuple[float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class RobotSpec(_Strict):
    radius: PositiveFloat = 1.0
    vmax: PositiveFloat = 0.5
    source: Point
    destination: Point
    t0: float = 0.0
    hold_after_arrival: Annotated[float, Field(ge=0)] | None = None


class DiscSpec(_Strict):
    type: Literal["disc"] = "disc"
    x: float
    y: float
    radius: PositiveFloat


class BoxSpec(_Strict):
    type: Literal["box"]
    x: float
    y: float
    width: PositiveFloat
    height: PositiveFloat
    angle_deg: float = 0.0


class PolygonSpec(_Strict):
    """A simple polygon, convex or concave, by its corners in order."""

    type: Literal["polygon"]
    points: list[Point] = Field(min_length=3)

    @field_validator("points")
    @classmethod
    def _simple(cls, pts: list[Point]) -> list[Point]:
        problem = polygon_problem(pts)
        if problem:
            raise ValueError(f"polygon: {problem}")
        return pts


def _obstacle_kind(value: Any) -> str:
    return value.get("type", "disc") if isinstance(value, dict) else getattr(value, "type", "")


StaticSpec = Annotated[
    Annotated[DiscSpec, Tag("disc")]
    | Annotated[BoxSpec, Tag("box")]
    | Annotated[PolygonSpec, Tag("polygon")],
    Discriminator(_obstacle_kind),
]


class MovingSpec(_Strict):
    radius: PositiveFloat
    trajectory: list[tuple[float, float, float]] = Field(min_length=1)
    leaves_on_arrival: bool = False

    @field_validator("trajectory")
    @classmethod
    def _times_increase(
        cls, w: list[tuple[float, float, float]]
    ) -> list[tuple[float, float, float]]:
        if any(b[0] < a[0] for a, b in itertools.pairwise(w)):
            raise ValueError("waypoint times must not decrease")
        return w


class ParamsSpec(_Strict):
    K: Annotated[int, Field(ge=1)] | None = None
    d_min: Annotated[float, Field(ge=0)] | None = None
    D_max: PositiveFloat | None = None
    l: PositiveFloat | None = None  # noqa: E741 (the thesis' name)
    t: PositiveFloat | None = None
    batch: Annotated[int, Field(ge=1)] | None = None
    goal_bias: Annotated[float, Field(ge=0, le=1)] | None = None
    greedy: Annotated[float, Field(ge=0, le=1)] | None = None
    time_weight: PositiveFloat | None = None
    wait_probability: Annotated[float, Field(ge=0, le=1)] | None = None
    slow_probability: Annotated[float, Field(ge=0, le=1)] | None = None
    shortcut: bool | None = None
    target_ratio: Annotated[float, Field(ge=1)] | None = None
    patience: Annotated[int, Field(ge=1)] | None = None
    max_expansions: Annotated[int, Field(ge=0)] | None = None
    margin: Annotated[float, Field(ge=0)] | None = None

    @model_validator(mode="after")
    def _distances(self) -> ParamsSpec:
        default = PlannerParams()
        d_min = default.d_min if self.d_min is None else self.d_min
        d_max = default.D_max if self.D_max is None else self.D_max
        if d_min >= d_max:
            raise ValueError(f"d_min ({d_min}) must be smaller than D_max ({d_max})")
        return self


class ProblemSpec(_Strict):
    robot: RobotSpec
    static_obstacles: list[StaticSpec] = []
    moving_obstacles: list[MovingSpec] = []
    algorithm: Literal[1, 2] = 2
    params: ParamsSpec = ParamsSpec()
    seed: int = 0


def to_problem(spec: ProblemSpec) -> PlanningProblem:
    """Resolve the parsed JSON into the planner's domain objects (defaults filled in)."""
    params = PlannerParams(algorithm=spec.algorithm, **spec.params.model_dump(exclude_none=True))
    discs: list[Disc] = []
    shapes: list[StaticShape] = []
    for o in spec.static_obstacles:
        if isinstance(o, DiscSpec):
            discs.append(Disc(o.x, o.y, o.radius))
        elif isinstance(o, BoxSpec):
            shapes.append(BoxObstacle(o.x, o.y, o.width, o.height, o.angle_deg))
        else:
            shapes.append(PolygonObstacle(tuple(o.points)))
    moving = [
        MovingDisc(m.radius, Trajectory(m.trajectory), m.leaves_on_arrival)
        for m in spec.moving_obstacles
    ]
    r = spec.robot
    return PlanningProblem(
        source=r.source,
        destination=r.destination,
        radius=r.radius,
        vmax=r.vmax,
        t0=r.t0,
        static=tuple(discs),
        moving=tuple(moving),
        shapes=tuple(shapes),
        hold_after_arrival=r.hold_after_arrival,
        params=params,
    )


class ProblemError(ValueError):
    """A problem file that cannot be planned; the message is one line naming the field."""


def parse_problem(text: str) -> tuple[PlanningProblem, int]:
    """Parse problem JSON; returns the problem and its seed, or raises ProblemError."""
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as e:
        raise ProblemError(f"not valid JSON: line {e.lineno} column {e.colno}: {e.msg}") from None
    try:
        spec = ProblemSpec.model_validate(raw)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "problem"
        extra = f" ({e.error_count() - 1} more)" if e.error_count() > 1 else ""
        message = str(first["msg"]).removeprefix("Value error, ")
        raise ProblemError(f"{where}: {message}{extra}") from None
    try:
        return to_problem(spec), spec.seed
    except ValueError as e:  # a check of the domain objects that the schema does not repeat
        raise ProblemError(str(e)) from None


def result_to_dict(result: PlanResult) -> dict[str, Any]:
    out: dict[str, Any] = {
        "found": result.found,
        "trajectory": [] if result.trajectory is None else result.trajectory.to_list(),
        "arrival_time": result.arrival_time,
        "plan_ms": round(result.plan_ms, 3),
        "paths_found": result.paths_found,
        "milestones": result.milestones,
        "expansions": result.expansions,
    }
    if not result.found:
        out["reason"] = result.reason
    return out


def run_plan_command(path: str) -> int:
    """``rune plan PROBLEM.json`` (``-``: stdin): print the result JSON; exit 0, or 1 if invalid."""
    name = "<stdin>" if path == "-" else path
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text(encoding="utf-8")
    except OSError as e:
        print(f"rune plan: cannot read {name}: {e.strerror or e}", file=sys.stderr)
        return 1
    try:
        problem, seed = parse_problem(text)
    except ProblemError as e:
        print(f"rune plan: {name}: invalid problem: {e}", file=sys.stderr)
        return 1
    result = plan(problem, np.random.default_rng(seed))
    print(json.dumps(result_to_dict(result)))
    return 0
