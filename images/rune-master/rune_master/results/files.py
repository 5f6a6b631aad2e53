"""What one results folder holds, read back into plain data.

``rune run`` leaves ``results/<scenario>-<timestamp>/`` with ``run.json`` (the run's metadata),
``scenario.json`` (the resolved scenario: random placements made concrete) and
``logs/<experiment id>/`` — the master's ``master.jsonl`` and every space's own JSON-lines log
under ``<space>/`` (the archive copied out of the container; older runs kept a ``rune/`` level,
so a space's log is looked for anywhere below its folder), and ``faults.jsonl`` when the run
had faults (one line per transition of a fault, see :mod:`rune_master.step.faults`; none, or an
empty file: no faults). Everything the summary and the plots show is computed from these files,
so a folder can be summarised again long after the run.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from rune_master.defaults import FAULTS_FILE
from runespace.logs import read_jsonl

#: The outcomes a line of the fault journal (``FAULTS_FILE``) may record.
FAULT_OUTCOMES = ("applied", "healed", "skipped", "failed")


class ResultsError(ValueError):
    """A results folder that lacks what the summary needs (names the file)."""


@dataclass
class RunFiles:
    folder: Path
    run: dict
    scenario: dict
    master: list[dict]
    map_manager: list[dict]
    robots: dict[str, list[dict]] = field(default_factory=dict)  # robot id → its log
    faults: list[dict] = field(default_factory=list)  # faults.jsonl's readable lines, in order
    faults_unreadable: int = 0  # lines of faults.jsonl skipped (not JSON, or not a transition)
    map_manager_name: str = "map_manager"
    logs_missing: dict[str, str] = field(default_factory=dict)  # space → why it has no log

    def master_events(self, kind: str) -> list[dict]:
        return [e for e in self.master if e.get("event") == kind]

    def map_manager_events(self, kind: str) -> list[dict]:
        return [e for e in self.map_manager if e.get("event") == kind]


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ResultsError(f"{path}: missing") from None
    except json.JSONDecodeError as e:
        raise ResultsError(f"{path}:{e.lineno}: not JSON: {e.msg}") from None


def _space_log(logs: Path, space: str) -> list[dict]:
    found = sorted((logs / space).rglob(f"{space}.jsonl")) if (logs / space).is_dir() else []
    return read_jsonl(found[0]) if found else []


def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _fault_line(text: str) -> dict | None:
    """One transition of the journal, or None when the line is not one (torn, or not JSON)."""
    try:
        e = json.loads(text)
    except json.JSONDecodeError:
        return None
    if not (isinstance(e, dict) and isinstance(e.get("fault"), str | int)
            and e.get("outcome") in FAULT_OUTCOMES and isinstance(e.get("step"), int)
            and _number(e.get("t"))):
        return None
    targets = e.get("targets")
    return {**e, "fault": str(e["fault"]), "kind": str(e.get("kind") or "unknown"),
            "targets": [str(t) for t in targets] if isinstance(targets, list) else []}


def read_faults(folder: Path) -> tuple[list[dict], int]:
    """``faults.jsonl``'s transitions in the order written, and how many lines were skipped
    (a blank line is not counted; a missing file is a run without faults)."""
    try:
        text = (Path(folder) / FAULTS_FILE).read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return [], 0
    lines = [line for line in text.splitlines() if line.strip()]
    readable = [e for e in map(_fault_line, lines) if e is not None]
    return readable, len(lines) - len(readable)


def _scenario(folder: Path, run: dict) -> dict:
    """The resolved scenario of the run; runs from before scenario.json re-resolve the file."""
    path = folder / "scenario.json"
    if path.exists():
        return _json(path)
    from rune_master.definitions import load_experiment

    try:
        return load_experiment(run["scenario_file"], run["definition_file"]).scenario.to_json()
    except (KeyError, OSError) as e:
        raise ResultsError(f"{path}: missing, and run.json names no readable scenario ({e})"
                           ) from None


def load_run(folder: Path) -> RunFiles:
    """Read a results folder; the experiment's logs are ``logs/<run.json's experiment>/``."""
    folder = Path(folder)
    run = _json(folder / "run.json")
    logs = folder / "logs" / str(run.get("experiment", ""))
    master = logs / "master.jsonl"
    if not master.exists():
        raise ResultsError(f"{master}: missing (run.json names experiment "
                           f"{run.get('experiment')!r})")
    scenario = _scenario(folder, run)
    ids = [r["id"] for r in scenario.get("robots", [])]
    robots = {rid: _space_log(logs, rid) for rid in ids}
    others = sorted(p.name for p in logs.iterdir() if p.is_dir() and p.name not in ids)
    mm = run.get("map_manager") or (others[0] if others else "map_manager")
    faults, unreadable = read_faults(folder)
    map_manager = _space_log(logs, mm)
    # what run.json says could not be collected, and any space whose log is not there
    missing = {str(k): str(v) for k, v in (run.get("logs_missing") or {}).items()}
    free = {r["id"] for r in scenario.get("robots", []) if r.get("free")}
    for space, log in ((mm, map_manager), *robots.items()):
        if space in free:  # an unmodified program's log is its output (results.programs)
            if not (logs / space).is_dir() or not any((logs / space).rglob("output.log")):
                missing.setdefault(space, f"no output.log below {logs / space}")
        elif not log:
            missing.setdefault(space, f"no {space}.jsonl below {logs / space}")
    return RunFiles(folder=folder, run=run, scenario=scenario, master=read_jsonl(master),
                    map_manager=map_manager, robots=robots, faults=faults,
                    faults_unreadable=unreadable, map_manager_name=mm,
                    logs_missing=dict(sorted(missing.items())))
