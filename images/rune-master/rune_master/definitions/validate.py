"""``rune validate FILE...``: check RUNE definition and scenario files, compiler style.

Each argument is a RUNE file (``.rune``, or any file whose first word opens a ``BGN…LIST``
section), a scenario file (``.yaml``/``.yml``), or a scenario directory holding
``scenario.yaml`` and ``experiment.rune`` — then both files are checked and cross-checked as
one experiment. Every problem prints as one line ``FILE:LINE:COL: message``; a valid file prints
a one-line summary. The exit status is 0 when every file is valid, 1 otherwise.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TextIO

from rune_master.definitions.errors import DefinitionError
from rune_master.definitions.experiment import load_experiment
from rune_master.definitions.files import read_head
from rune_master.definitions.rune import load_definition
from rune_master.definitions.rune_syntax import STATEMENTS
from rune_master.definitions.scenario import load_scenario

SCENARIO_FILE = "scenario.yaml"
DEFINITION_FILE = "experiment.rune"


def looks_like_rune(path: Path) -> bool:
    """True for a ``.rune`` file or one whose first word (after comments) is ``BGN<X>LIST``."""
    if path.suffix == ".rune":
        return True
    if path.suffix in (".yaml", ".yml"):
        return False
    head = read_head(path, 4096)
    if head is None:  # not a regular file: read_input says so, whichever kind it is read as
        return False
    for line in head.splitlines():
        words = line.split("#", 1)[0].split("//", 1)[0].split()
        if words:
            return words[0] in {f"BGN{k}LIST" for k in STATEMENTS}
    return False


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def check(path: Path) -> str:
    """A summary of one valid input; raises DefinitionError for an invalid one."""
    if path.is_dir():
        exp = load_experiment(path / SCENARIO_FILE, path / DEFINITION_FILE)
        return (f"{path}: ok (experiment: {_count(len(exp.scenario.robots), 'robot')}, "
                f"{_count(len(exp.definition.spaces), 'space')})")
    if looks_like_rune(path):
        d = load_definition(path)
        spaces, conduits = _count(len(d.spaces), "space"), _count(len(d.conduits), "conduit")
        return f"{path}: ok ({spaces}, {conduits})"
    s = load_scenario(path)
    return f"{path}: ok ({_count(len(s.robots), 'robot')}, {_count(len(s.obstacles), 'obstacle')})"


def run_validate(files: list[str], out: TextIO | None = None) -> int:
    """Check every file; print problems (or a summary) per file; 0 when all are valid."""
    out = out or sys.stdout
    status = 0
    for name in files:
        try:
            print(check(Path(name)), file=out)
        except DefinitionError as exc:
            status = 1
            for problem in exc.problems:
                print(problem, file=out)
    return status
