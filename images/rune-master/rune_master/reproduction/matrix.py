"""The runs of a reproduction: every scenario × planner setting × algorithm × seed, one at a time.

Each run is the user's own command, ``rune run <scenario folder> --mode fast --algorithm A
--planner SETTING --seed S``, in a folder of its own under ``<out>/runs/<name>/`` (its output in
``rune-run.log`` beside the results folder). When it has ended, its record — what the statistics
need from its ``run.json`` and ``summary.json``, the per-robot rows included — is appended to
``<out>/runs.jsonl`` at once, so an interrupted reproduction resumes where it stopped: a run
whose record is there is not run again; a run folder without a record (a run cut off) is removed
and run again. A run that failed, or left no summary, is recorded with its state and why; a run
interrupted by Ctrl-C is let tear down and is not recorded.

The order is scenario, then seed, then setting, then algorithm: a matrix cut short holds whole
seeds (both algorithms under both settings), so what it holds can already be paired.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from rune_master.reproduction.statistics import Cell
from runespace.logs import read_jsonl

#: The per-robot fields of summary.json a record keeps.
ROBOT_FIELDS = ("id", "arrived", "time_to_goal_s", "ideal_s", "waiting_s", "turns", "replans",
                "plan_failures", "plan_ms_p50", "path_m", "straight_m")
RUNS_FILE = "runs.jsonl"


@dataclass(frozen=True)
class RunKey:
    cell: Cell
    seed: int

    @property
    def name(self) -> str:
        c = self.cell
        return f"{c.scenario}-{c.setting}-alg{c.algorithm}-seed{self.seed:03d}"


def plan(scenarios: Sequence[str], settings: Sequence[str], algorithms: Sequence[int],
         seeds: Iterable[int]) -> list[RunKey]:
    seeds = list(seeds)
    return [RunKey(Cell(scenario, setting, algorithm), seed)
            for scenario in scenarios for seed in seeds for setting in settings
            for algorithm in algorithms]


def read_records(path: Path) -> list[dict]:
    """The records of ``runs.jsonl``, the last one of a run winning (a torn last line skipped)."""
    if not path.exists():
        return []
    by_name = {r["name"]: r for r in read_jsonl(path) if isinstance(r, dict) and "name" in r}
    return list(by_name.values())


def record_of(key: RunKey, out: Path, wall_s: float, exit_code: int) -> dict:
    """What the statistics need of one finished run, from its results folder."""
    record: dict = {"name": key.name, "scenario": key.cell.scenario,
                    "setting": key.cell.setting, "algorithm": key.cell.algorithm,
                    "seed": key.seed, "wall_s": round(wall_s, 1), "exit_code": exit_code}
    folders = sorted(p.parent for p in out.glob("*/run.json"))
    if not folders:
        return {**record, "state": "failed", "why": f"no results folder (see {out}/rune-run.log)",
                "robots": []}
    folder = folders[-1]
    run = json.loads((folder / "run.json").read_text(encoding="utf-8"))
    # the results folder relative to the reproduction's own (OUT/runs/<name>/<folder>)
    record.update(state=run.get("state"), why=run.get("why"),
                  results=str(folder.relative_to(out.parent.parent)),
                  leftovers=len(run.get("leftovers") or []))
    summary_path = folder / "summary.json"
    if not summary_path.exists():
        return {**record, "state": "failed", "why": f"no summary.json ({run.get('why')})",
                "robots": []}
    s = json.loads(summary_path.read_text(encoding="utf-8"))
    record.update(steps=s.get("steps"), collisions=s.get("collisions"),
                  arrived=s.get("arrived"), robot_count=s.get("robot_count"),
                  emulated_s=s.get("emulated_s"),
                  delivery=(s.get("application") or {}).get("delivery"),
                  robots=[{f: r.get(f) for f in ROBOT_FIELDS} for r in s.get("robots", [])])
    return record


def run_one(key: RunKey, scenarios_dir: Path, runs_dir: Path, rune: Sequence[str]) -> dict:
    """Run one cell's seed with the user's command; its record (never raises for a bad run)."""
    out = runs_dir / key.name
    shutil.rmtree(out, ignore_errors=True)  # a run cut off before its record: start afresh
    out.mkdir(parents=True)
    c = key.cell
    cmd = [*rune, "run", str(scenarios_dir / c.scenario), "--mode", "fast",
           "--algorithm", str(c.algorithm), "--planner", c.setting, "--seed", str(key.seed),
           "--results", str(out), "--port", "0"]
    t0 = time.monotonic()
    with (out / "rune-run.log").open("w", encoding="utf-8") as log:
        log.write(" ".join(cmd) + "\n")
        log.flush()
        run = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        try:
            code = run.wait()
        except KeyboardInterrupt:
            # Ctrl-C: the run tears down what it started (it may have had the signal from the
            # terminal already; a second one changes nothing), and stays unrecorded
            run.send_signal(signal.SIGINT)
            run.wait()
            raise
    return record_of(key, out, time.monotonic() - t0, code)


def run_matrix(keys: Sequence[RunKey], out: Path, scenarios_dir: Path, rune: Sequence[str],
               on_run: Callable[[RunKey, dict, bool], None] = lambda key, record, reused: None
               ) -> list[dict]:
    """Every run of ``keys`` not yet recorded in ``out/runs.jsonl``, one after another; the
    records of all of them. ``on_run(key, record, reused)`` follows each."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / RUNS_FILE
    done = {r["name"]: r for r in read_records(path)}
    records = []
    for key in keys:
        if key.name in done:
            records.append(done[key.name])
            on_run(key, done[key.name], True)
            continue
        record = run_one(key, scenarios_dir, out / "runs", rune)
        with path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
        records.append(record)
        on_run(key, record, False)
    return records
