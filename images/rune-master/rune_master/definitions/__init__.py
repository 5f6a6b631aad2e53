"""rune_master.definitions: what an experiment is, read from its two files.

An experiment is described by two files, as in the thesis:

* a **RUNE definition file** (``experiment.rune``, Appendix C): the SPACEs (name, host, module)
  and the directed CONDUITs between them, with a compact form for large experiments (name
  ranges ``rb[001-100]``, endpoint patterns ``rb*``) and an optional MODULE list that maps module
  names to container images (:mod:`.rune_syntax` → :mod:`.rune`, :mod:`.modules`);
* a **scenario file** (``scenario.yaml``, chapter 6.1): environment, robots, obstacles, random
  placement, planner, sensors, timing (:mod:`.scenario_schema` → :mod:`.scenario`,
  :mod:`.random_layout`).

Both are parsed raw, then resolved into frozen data (:class:`ExperimentDefinition`,
:class:`Scenario`); :func:`load_experiment` cross-checks the two. Every problem is a
:class:`Problem` with file, line and column, raised together in one :class:`DefinitionError`.
"""

from rune_master.definitions.definition import ExperimentDefinition, Space
from rune_master.definitions.errors import DefinitionError, Position, Problem
from rune_master.definitions.experiment import Experiment, cross_check, load_experiment
from rune_master.definitions.faults import Fault, FaultModel
from rune_master.definitions.modules import (
    KINDS,
    ModuleBinding,
    ModuleRegistry,
    UnknownModuleError,
    default_registry,
)
from rune_master.definitions.rune import MAX_SPACES, expand_range, load_definition, parse_definition
from rune_master.definitions.scenario import (
    PRESETS,
    ScenarioFile,
    load_scenario,
    load_scenario_file,
    parse_scenario,
    read_scenario,
)
from rune_master.definitions.scenario_schema import ScenarioModel, scenario_json_schema
from runespace.scenario import (
    Circle,
    Environment,
    Motion,
    Obstacle,
    Planner,
    Radio,
    Robot,
    Scenario,
    Sensors,
)

__all__ = [
    "KINDS",
    "MAX_SPACES",
    "PRESETS",
    "Circle",
    "DefinitionError",
    "Environment",
    "Experiment",
    "ExperimentDefinition",
    "Fault",
    "FaultModel",
    "ModuleBinding",
    "ModuleRegistry",
    "Motion",
    "Obstacle",
    "Planner",
    "Position",
    "Problem",
    "Radio",
    "Robot",
    "Scenario",
    "ScenarioFile",
    "ScenarioModel",
    "Sensors",
    "Space",
    "UnknownModuleError",
    "cross_check",
    "default_registry",
    "expand_range",
    "load_definition",
    "load_experiment",
    "load_scenario",
    "load_scenario_file",
    "parse_definition",
    "parse_scenario",
    "read_scenario",
    "scenario_json_schema",
]
