"""Scenario files: YAML → pydantic raw model → resolved :class:`Scenario`, errors with lines.

Loading goes in three steps (raw, checked, resolved), so each kind of error has one place:

1. *compose*: the YAML node tree, which keeps a line and column for every value
   (:mod:`.yaml_nodes`); YAML syntax errors and duplicate keys are reported here;
2. *validate*: :class:`~.scenario_schema.ScenarioModel` checks types and ranges; each pydantic
   error's path (``robots[2].radius``) is mapped back to its node's line;
3. *resolve*: presets filled in (Table 6.1 plus the radio settings of docs/qomet-model.md §8),
   robot defaults applied, random placement expanded from its seed, ids and priorities checked
   for uniqueness, sources and destinations checked against the fixed obstacles.

The environment presets meet the thesis' connection ranges (Table 6.2), each with its own
setting: ``indoor`` α 5.6, σ 2.0, Pt 15 dBm, a link lasting while the loss rate at 1 Mb/s is below
1 % (≈ 18.3 m); ``outdoor`` α 3.32, σ 2.0, Pt 10 dBm, a link lasting until the frame error rate at
1 Mb/s reaches QOMET's cap (≈ 99.4 m). Any field given next to a preset overrides it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from fnmatch import fnmatchcase
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import ValidationError

from channel.presets import PRESETS as CHANNEL_PRESETS
from rune_master.definitions import mobility, yaml_nodes
from rune_master.definitions.errors import DefinitionError, Position, Problem
from rune_master.definitions.faults import FaultModel, Locate
from rune_master.definitions.files import read_input
from rune_master.definitions.random_layout import PlacementError, place_random
from rune_master.definitions.rune import is_pattern, select_spaces
from rune_master.definitions.scenario_schema import (
    SHAPES,
    BoxObstacleModel,
    CaptureModel,
    EnvironmentModel,
    NetworkModel,
    ObstacleModel,
    PolygonObstacleModel,
    RobotModel,
    ScenarioModel,
)
from runespace import shapes
from runespace.scenario import (
    CAPTURE_TAPS,
    FIXED,
    STEERED,
    Box,
    Capture,
    Circle,
    Environment,
    Flow,
    FreeRunning,
    Motion,
    Network,
    Obstacle,
    Planner,
    Polygon,
    Radio,
    Robot,
    Scenario,
    Sensors,
)

#: Environment presets: Table 6.1's α and σ, with the transmit power that gives Table 6.2's
#: range. The values are channel's (:mod:`channel.presets`), the one place they are defined.
PRESETS: dict[str, dict[str, Any]] = {
    name: {"alpha": p.environment.alpha, "sigma": p.environment.sigma_db,
           "pt_dbm": p.radio.pt_dbm}
    for name, p in CHANNEL_PRESETS.items()
}
#: Without a preset: QOMET's own defaults.
PLAIN = {"sigma": 0.0, "pt_dbm": 20.0}


@dataclass(frozen=True)
class ScenarioFile:
    """A scenario file as read: the resolved scenario, and its ``faults:`` still to be resolved
    against the RUNE file (they name spaces, which only the definition has)."""

    scenario: Scenario
    faults: tuple[FaultModel, ...] = ()
    locate: Callable[[int], Locate] = lambda i: _nowhere
    where: Callable[[int], Position | None] = lambda i: None


def _nowhere(loc: tuple[str | int, ...], message: str) -> Problem:
    return Problem(Position("<scenario>", 1, 1), message)


def load_scenario(path: str | Path) -> Scenario:
    """Read, validate and resolve a scenario file; raises DefinitionError listing the problems."""
    return load_scenario_file(path).scenario


def load_scenario_file(path: str | Path) -> ScenarioFile:
    """:func:`load_scenario`, with the file's faults."""
    return read_scenario(read_input(path, "scenario file"), str(path))


def parse_scenario(text: str, file: str = "<string>") -> Scenario:
    """Validate and resolve a scenario given as YAML text."""
    return read_scenario(text, file).scenario


def read_scenario(text: str, file: str = "<string>") -> ScenarioFile:
    """:func:`parse_scenario`, with the file's faults."""
    root = yaml_nodes.compose(text, file)
    if root is None:
        raise DefinitionError.at(file, 1, 1, "empty scenario file: expected a mapping with "
                                             "environment and robots")
    problems = yaml_nodes.duplicate_keys(root, file)
    data = yaml_nodes.construct(root, file)
    try:
        model = ScenarioModel.model_validate(data)
    except ValidationError as exc:
        problems.extend(_pydantic_problems(exc, root, file))
    if problems:
        raise DefinitionError(sorted(problems, key=lambda p: (p.where.line, p.where.col)))
    where = _Locator(root, file)
    return ScenarioFile(_resolve(model, where, _default_name(file)), tuple(model.faults),
                        lambda i: lambda loc, message: where.problem(("faults", i, *loc), message),
                        lambda i: where.at("faults", i))


def _default_name(file: str) -> str:
    """A scenario without ``name`` is called after its directory (``scenarios/scenario3``),
    spelt as :data:`~.scenario_schema.NAME_PATTERN` allows (it names the results folder)."""
    if file.startswith("<"):
        return "scenario"
    path = Path(file).resolve()
    name = path.parent.name if path.stem == "scenario" else path.stem
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", name).lstrip(".")[:63]
    return name or "scenario"


class _Locator:
    """Turns a path in the scenario (``("robots", 2, "id")``) into a file position."""

    def __init__(self, root: yaml.Node, file: str) -> None:
        self.root, self.file = root, file

    def at(self, *loc: str | int, key: bool = False) -> Position:
        node, _ = yaml_nodes.locate(self.root, loc, SHAPES, key=key)
        return yaml_nodes.position(self.file, node)

    def problem(self, loc: tuple[str | int, ...], message: str, *, key: bool = False) -> Problem:
        _, path = yaml_nodes.locate(self.root, loc, SHAPES)
        return Problem(self.at(*loc, key=key), f"{path}: {message}" if path else message)


def _pydantic_problems(exc: ValidationError, root: yaml.Node, file: str) -> list[Problem]:
    where = _Locator(root, file)
    problems = []
    for err in exc.errors(include_url=False):
        message = err["msg"].removeprefix("Value error, ")
        unknown = err["type"] == "extra_forbidden"
        if unknown:
            message = "unknown field (misspelt?)"
        loc = err["loc"]
        if err["type"] == "greater_than" and len(loc) >= 2 and loc[-2] == "box":
            message = f"degenerate box: {loc[-1]} must be greater than 0, not {err['input']}"
        if err["type"] == "too_short" and loc[-2:] == ("polygon", "points"):
            message = f"a polygon needs at least 3 vertices, got {len(err['input'])}"
        problems.append(where.problem(tuple(err["loc"]), message, key=unknown))
    return problems


def resolve_environment(env: EnvironmentModel) -> Environment:
    """Fill a preset's values in under the fields the file gives."""
    base = PRESETS[env.preset] if env.preset else {**PLAIN, "alpha": env.alpha}
    radio = env.radio
    pt = radio.pt_dbm if radio.pt_dbm is not None else base["pt_dbm"]
    return Environment(
        preset=env.preset,
        alpha=env.alpha if env.alpha is not None else base["alpha"],
        sigma=env.sigma if env.sigma is not None else base["sigma"],
        wall_db=env.wall_db,
        noise_dbm=env.noise_dbm,
        interference=env.interference,
        radio=Radio(pt, radio.antenna_gain_dbi, radio.adapter, radio.standard, radio.channel,
                    radio.packet_size, radio.internal_delay_ms),
    )


def _obstacle(raw: ObstacleModel, at: Position) -> Obstacle:
    if isinstance(raw, BoxObstacleModel):
        return Obstacle(raw.id, Box(raw.width, raw.height, raw.angle_deg), raw.position,
                        raw.priority, None, at)
    if isinstance(raw, PolygonObstacleModel):
        polygon = Polygon(tuple(raw.points))
        return Obstacle(raw.id, polygon, polygon.centroid, raw.priority, None, at)
    motion = None
    if raw.moving is not None:
        motion = Motion(tuple(raw.moving.waypoints), raw.moving.speed, raw.moving.loop)
    return Obstacle(raw.id, Circle(raw.radius), raw.position, raw.priority, motion, at)


def _resolve(model: ScenarioModel, where: _Locator, default_name: str) -> Scenario:
    defaults = model.robot_defaults
    listed, robot_problems = _robots(model, where)
    robots = tuple(listed)
    obstacles = tuple(_obstacle(o, where.at("obstacles", i, "id"))
                      for i, o in enumerate(model.obstacles))
    if model.random is not None:
        try:
            more_robots, more_obstacles = place_random(
                model.random, np.random.default_rng(model.random.seed),
                robot_radius=defaults.radius, max_velocity=defaults.max_velocity,
                fixed_robots=robots, fixed_obstacles=obstacles)
        except PlacementError as exc:
            raise DefinitionError([where.problem(("random",), str(exc))]) from exc
        at = where.at("random")
        robots += tuple(dataclasses.replace(r, where=at) for r in more_robots)
        obstacles += tuple(dataclasses.replace(o, where=at) for o in more_obstacles)
    problems = robot_problems + _cross_check(robots, obstacles, len(model.robots),
                                             len(model.obstacles), where)
    network, network_problems = _network(model.network, model.mode, robots, where)
    problems += network_problems
    capture, capture_problems = _capture(model.capture, robots, where)
    problems += capture_problems
    if problems:
        raise DefinitionError(sorted(problems, key=lambda p: (p.where.line, p.where.col)))
    p = model.planner
    return Scenario(
        name=model.name or default_name, environment=resolve_environment(model.environment),
        robots=robots, obstacles=obstacles,
        planner=Planner(p.algorithm, p.K, p.d_min, p.D_max, p.l, p.t, p.setting),
        sensors=Sensors(model.sensors.visual_range, model.sensors.neighbour_timeout_s),
        step_ms=model.step_ms,
        time_limit_s=model.time_limit_s, mode=model.mode, on_arrival=model.on_arrival,
        seed=model.seed, description=model.description or "", network=network,
        capture=capture, file=where.file,
    )


def _robots(model: ScenarioModel, where: _Locator) -> tuple[list[Robot], list[Problem]]:
    """The listed robots; a free-running one's trajectory made from its mobility, its
    priority above every other robot's when it gives none."""
    defaults, robots, problems = model.robot_defaults, [], []
    given = [r.priority for r in model.robots if r.priority is not None]
    above = max(given, default=0)
    for i, r in enumerate(model.robots):
        at = where.at("robots", i, "id")
        if r.free is None:
            missing = [k for k in ("priority", "source", "destination") if getattr(r, k) is None]
            for k in missing:  # as the schema says it of any other required field
                problems.append(Problem(where.at("robots", i),
                                        f"robots[{i}].{k}: Field required"))
            if missing:
                continue
            robots.append(Robot(r.id, r.priority, r.radius or defaults.radius, r.source,
                                r.destination, r.max_velocity or defaults.max_velocity, at))
            continue
        if r.priority is None:
            above += 1
        try:
            free, vmax = _free(r, ("robots", i, "free"), where, defaults.max_velocity)
        except DefinitionError as exc:
            problems += exc.problems
            continue
        first, last = free.trajectory[0], free.trajectory[-1]
        robots.append(Robot(r.id, above if r.priority is None else r.priority,
                            r.radius or defaults.radius, (first[1], first[2]),
                            r.destination or (last[1], last[2]), vmax, at, free))
    return robots, problems


def _free(r: RobotModel, loc: tuple[str | int, ...], where: _Locator, default_vmax: float,
          ) -> tuple[FreeRunning, float]:
    """A free-running robot's mobility resolved, and its maximum velocity (a fixed
    trajectory's own top speed unless the robot says otherwise: it is followed as given)."""
    f = r.free
    assert f is not None
    steering, source = FIXED, ""
    if (f.steered or f.waypoints is not None) and r.source is None:
        raise DefinitionError([where.problem(loc[:-1], "source is required: a steered "
                                             "robot, or one on waypoints, starts there")])
    if f.steered:
        trajectory, steering, source = [(0.0, *r.source)], STEERED, "steered"
    elif f.waypoints is not None:
        try:
            trajectory = mobility.through_waypoints(r.source, f.waypoints, f.speed,
                                                    start_s=f.start_s)
        except ValueError as exc:
            raise DefinitionError([where.problem((*loc, "waypoints"), str(exc))]) from None
        source = f"{len(f.waypoints)} waypoints"
    else:
        tr = f.trace
        assert tr is not None
        base = None if where.file.startswith("<") else os.path.dirname(where.file) or "."
        try:
            trajectory = mobility.read_trace(tr.file, tr.text, tr.format, tr.node, base)
        except DefinitionError as exc:
            # the trace's own FILE:LINE, and where the scenario names it
            raise DefinitionError([*exc.problems, where.problem(
                (*loc, "trace"), f"in the {tr.format} trace it names")]) from None
        trajectory = mobility.shifted(trajectory, tr.offset)
        source = f"{tr.format} trace {tr.file or '(inline)'} node {tr.node}"
    top = mobility.top_speed(trajectory)
    if not math.isfinite(top):
        raise DefinitionError([where.problem((*loc,), "its trajectory jumps (two places at one "
                                             "time): no speed can follow it")])
    vmax = r.max_velocity or (default_vmax if steering == STEERED or top == 0 else top)
    return FreeRunning(tuple(trajectory), steering,
                       None if f.command is None else tuple(f.command),
                       tuple(sorted(f.environment.items())), source), vmax


def _network(model: NetworkModel, mode: str, robots: tuple[Robot, ...], where: _Locator,
             ) -> tuple[Network, list[Problem]]:
    """The ``network:`` section resolved: forwarding globs to robot ids, flows checked."""
    ids = [r.id for r in robots]
    problems: list[Problem] = []
    forwarding: list[str] = []
    for i, pattern in enumerate(model.forwarding):
        matched = [r for r in ids if fnmatchcase(r, pattern)]
        if not matched:
            problems.append(where.problem(("network", "forwarding", i),
                                          f"{pattern!r} names no robot"))
        forwarding += [r for r in matched if r not in forwarding]
    flows = []
    for i, f in enumerate(model.flows):
        for key, robot in (("from", f.source), ("to", f.destination)):
            if robot not in ids:
                problems.append(where.problem(("network", "flows", i, key),
                                              f"no robot {robot!r}"))
        if f.source == f.destination:
            problems.append(where.problem(("network", "flows", i), "a flow needs two robots"))
        flows.append(Flow(f.source, f.destination))
    if model.hello_hz and model.medium != "per_receiver":
        problems.append(where.problem(("network", "hello_hz"), "a broadcast reaches its "
                                      "receivers only with medium: per_receiver"))
    if (forwarding or model.routing != "none") and model.medium != "per_receiver":
        # on the sender's own egress, a robot with CAP_NET_ADMIN could undo its shaping
        problems.append(where.problem(("network",), "forwarding robots and routing need "
                                      "medium: per_receiver (shaped on the bridge, out of "
                                      "their reach)"))
    if model.routing != "none":
        if not forwarding:
            problems.append(where.problem(("network", "routing"),
                                          f"{model.routing} runs on forwarding robots; "
                                          "network.forwarding names none"))
        if mode != "realtime":
            problems.append(where.problem(("network", "routing"),
                                          f"{model.routing} keeps real time (its hellos and "
                                          "timeouts): mode must be realtime"))
    return Network(model.medium, tuple(forwarding), model.routing, tuple(flows),
                   model.hello_hz), problems


def _capture(model: CaptureModel | None, robots: tuple[Robot, ...], where: _Locator,
             ) -> tuple[Capture | None, list[Problem]]:
    """The ``capture:`` section resolved: its patterns to robot ids, as CONDUITs name spaces."""
    if model is None:
        return None, []
    ids = [r.id for r in robots]
    problems: list[Problem] = []
    spaces: list[str] = []
    for i, pattern in enumerate(model.spaces):
        try:
            matched = select_spaces(pattern, ids, hint=False)
        except ValueError:
            problems.append(where.problem(("capture", "spaces", i),
                                          f"{pattern!r} names no robot of this scenario"
                                          if is_pattern(pattern) else
                                          f"{pattern!r}: not every robot it names is in this "
                                          f"scenario"))
            continue
        spaces += [r for r in matched if r not in spaces]
    return Capture(tuple(spaces), CAPTURE_TAPS[model.taps], model.snaplen), problems


def _cross_check(
    robots: tuple[Robot, ...], obstacles: tuple[Obstacle, ...], n_robots: int, n_obstacles: int,
    where: _Locator,
) -> list[Problem]:
    """Unique ids and priorities; robots start and end clear of obstacles and of each other."""

    def loc(kind: str, i: int, *rest: str) -> tuple[str | int, ...]:
        fixed = n_robots if kind == "robots" else n_obstacles
        return (kind, i, *rest) if i < fixed else ("random",)

    problems: list[Problem] = []
    seen: dict[str, str] = {}
    for kind, items in (("robots", robots), ("obstacles", obstacles)):
        for i, item in enumerate(items):
            if item.id in seen:
                problems.append(where.problem(loc(kind, i, "id"),
                                              f"duplicate id {item.id!r} (already used by "
                                              f"{seen[item.id]})"))
            seen.setdefault(item.id, f"{kind}[{i}]")
    priorities: dict[int, str] = {}
    for i, rb in enumerate(robots):
        if rb.priority in priorities:
            problems.append(where.problem(loc("robots", i, "priority"), f"priority {rb.priority} "
                                          f"is also {priorities[rb.priority]}'s; priorities "
                                          "must differ"))
        priorities.setdefault(rb.priority, rb.id)
        problems += _clearance(i, rb, robots, obstacles, where, loc)
    return problems


def _clearance(
    i: int, rb: Robot, robots: tuple[Robot, ...], obstacles: tuple[Obstacle, ...],
    where: _Locator, loc: Callable[..., tuple[str | int, ...]],
) -> list[Problem]:
    problems = []
    fixed = [(ob, ob.geometry()) for ob in obstacles if ob.motion is None]
    for end in ("source", "destination"):
        point = getattr(rb, end)
        for ob, body in fixed:
            if isinstance(body, shapes.Circle):
                overlaps = math.dist(point, ob.position) < rb.radius + ob.radius
            else:  # the nearest point of the shape, not its centre
                overlaps = shapes.point_gap(body, point) < rb.radius
            if overlaps:
                problems.append(where.problem(loc("robots", i, end),
                                              f"{rb.id}'s {end} overlaps obstacle {ob.id}"))
    for other in robots[:i]:
        if math.dist(rb.source, other.source) < rb.radius + other.radius:
            problems.append(where.problem(loc("robots", i, "source"),
                                          f"{rb.id} starts overlapping {other.id}"))
    return problems
