"""What a run writes into its results folder while it ends: ``run.json``, ``scenario.json``,
the master's log, and the tar.gz of every log (``GET …/logs``). :mod:`.summary` and
:mod:`.plots` then read them back (:mod:`.files`)."""

from __future__ import annotations

import io
import json
import tarfile
from collections.abc import Iterable
from pathlib import Path


def write_master_log(logs: Path, events: Iterable[dict]) -> Path:
    """``<logs>/master.jsonl``: every event of the run, one JSON line each."""
    path = logs / "master.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(e) + "\n" for e in events))
    return path


def write_run_files(folder: Path, run: dict, scenario: dict, logs: Path,
                    events: Iterable[dict]) -> None:
    """``run.json`` (what ran, how it ended, what teardown left), ``scenario.json`` (the
    resolved scenario) and the master's log."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "run.json").write_text(json.dumps(run, indent=2) + "\n")
    (folder / "scenario.json").write_text(json.dumps(scenario, indent=2) + "\n")
    write_master_log(logs, events)


def logs_tarball(logs: Path, name: str) -> bytes:
    """Every space's logs and the master's, as one tar.gz whose top folder is ``name``."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        tar.add(logs, arcname=name)
    return buf.getvalue()
