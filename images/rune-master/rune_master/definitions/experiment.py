"""An experiment: a scenario (what happens) plus a RUNE definition (what runs where), checked
against each other.

The scenario's robots and the definition's robot spaces are the same things seen from two files,
so they must agree one to one (a robot's id is its space's name), and there must be exactly one
Map Manager to emulate their hardware. Every mismatch is reported with the position of the robot
in the YAML file or of the SPACE in the RUNE file.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rune_master.definitions.definition import ExperimentDefinition, Space
from rune_master.definitions.errors import DefinitionError, Position, Problem
from rune_master.definitions.faults import Fault, contradictions, resolve_faults
from rune_master.definitions.modules import ROBOT_KINDS, ModuleRegistry
from rune_master.definitions.rune import load_definition
from rune_master.definitions.scenario import ScenarioFile, load_scenario_file
from runespace.scenario import Robot, Scenario


@dataclass(frozen=True)
class Experiment:
    scenario: Scenario
    definition: ExperimentDefinition
    faults: tuple[Fault, ...] = ()  # the scenario's ``faults:``, resolved against the spaces

    @property
    def map_manager(self) -> Space:
        return self.definition.map_managers[0]

    def robot_space(self, robot_id: str) -> Space:
        return self.definition.space(robot_id)

    def robot(self, space_name: str) -> Robot:
        return self.scenario.robot(space_name)


def load_experiment(
    scenario_path: str | Path, definition_path: str | Path, registry: ModuleRegistry | None = None
) -> Experiment:
    """Load both files and cross-check them; raises DefinitionError listing every problem."""
    return combine(lambda: load_scenario_file(scenario_path),
                   lambda: load_definition(definition_path, registry))


def combine(read_scenario: Callable[[], ScenarioFile],
            read_definition: Callable[[], ExperimentDefinition]) -> Experiment:
    """Read both halves (from files or text), then cross-check; every problem of both at once."""
    problems: list[Problem] = []
    file = definition = None
    try:
        file = read_scenario()
    except DefinitionError as exc:
        problems += exc.problems
    try:
        definition = read_definition()
    except DefinitionError as exc:
        problems += exc.problems
    if file is None or definition is None:
        raise DefinitionError(problems)
    problems = cross_check(file.scenario, definition)
    if problems:
        raise DefinitionError(problems)
    faults = _faults(file, definition)
    return Experiment(file.scenario, definition, tuple(faults))


def _faults(file: ScenarioFile, definition: ExperimentDefinition) -> list[Fault]:
    """The scenario's faults against the definition's spaces; any problem is raised."""
    robots = [s.name for s in definition.robots]
    step_s = file.scenario.step_s
    faults, problems = resolve_faults(
        file.faults, spaces=definition.names, robots=robots,
        map_manager=definition.map_managers[0].name, step_s=step_s, locate=file.locate,
        where=file.where)
    problems += contradictions(faults, robots, step_s, file.locate)
    if problems:
        raise DefinitionError(sorted(problems, key=lambda p: (p.where.line, p.where.col)))
    return faults


def cross_check(scenario: Scenario, definition: ExperimentDefinition) -> list[Problem]:
    """Robots ↔ robot spaces one to one, and exactly one map manager."""
    file = definition.file
    top = Position(file, 1, 1)
    problems: list[Problem] = []
    managers = definition.map_managers
    if not managers:
        problems.append(Problem(top, "no map manager: expected one SPACE whose module is a map "
                                     "manager, e.g. SPACE(map_manager, local, map_manager.so.1)"))
    for extra in managers[1:]:
        problems.append(Problem(extra.where or top, f"second map manager {extra.name!r} (the "
                                                    f"first is {managers[0].name!r}); "
                                                    "an experiment has exactly one"))
    ids = set(scenario.robot_ids)
    for robot in scenario.robots:
        space = definition.space(robot.id) if robot.id in definition else None
        at = robot.where or Position(scenario.file, 1, 1)
        if space is None:
            problems.append(Problem(at, f"robot {robot.id!r} has no SPACE in {file}"))
        elif space.kind not in ROBOT_KINDS:
            problems.append(Problem(space.where or top, f"space {robot.id!r} runs module "
                                    f"{space.module!r} (a {space.kind}), but {robot.id!r} is a "
                                    f"robot of {scenario.file}"))
        elif (space.kind == "free") != (robot.free is not None):
            problems.append(Problem(space.where or top, (
                f"space {robot.id!r} runs module {space.module!r}, a free-running one, but "
                f"{robot.id!r} of {scenario.file} has no free: (how it moves)")
                if space.kind == "free" else (
                f"robot {robot.id!r} of {scenario.file} is free-running (free:), but its "
                f"space runs module {space.module!r}, a {space.kind}: register its image as "
                "kind free (MODULE(pattern, free, image))")))
    problems += free_running_problems(scenario, definition)
    for space in definition.robots:
        if space.name not in ids:
            problems.append(Problem(space.where or top, f"robot space {space.name!r} is not a "
                                                        f"robot of {scenario.file}"))
    return problems


def free_running_problems(scenario: Scenario, definition: ExperimentDefinition) -> list[Problem]:
    """A free-running space keeps its own (real) time: in fast mode, an error at its SPACE.
    Checked again when a run's mode is set over the API or the command line."""
    if scenario.mode == "realtime":
        return []
    top = Position(definition.file, 1, 1)
    return [Problem(space.where or top, f"space {space.name!r} is free-running (module "
                                        f"{space.module!r}): it keeps real time and no barrier, "
                                        f"so the run must be realtime, not {scenario.mode}")
            for space in definition.free_running]
