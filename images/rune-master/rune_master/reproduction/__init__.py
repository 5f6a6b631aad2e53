"""Chapter 7 reproduced over many seeds: ``rune reproduce`` (``make reproduce``).

The thesis compares its two connection algorithms on one run each (Figures 7.1–7.3). This
package runs the comparison as an experiment: scenarios × planner settings (``thesis``: section
3.2 as written, ``project``: this project's defaults) × Algorithms 1 and 2 × seeds, in fast
mode, one run after another with the images already built (:mod:`.matrix`); then per cell the
mean and 95 % interval of every measure and a paired test of Algorithm 1 against Algorithm 2
on the same seeds (:mod:`.statistics`), the figures in the thesis' form with the spread over
seeds (:mod:`.figures`), and ``statistics.json``, ``table.md`` and the ``reproduce:`` lines
(:mod:`.report`). Everything after the runs is computed from ``runs.jsonl`` alone, so
``rune reproduce --analyse-only`` redraws a finished reproduction (or the one kept in
``docs/reproduction/``) without running anything.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from rune_master.reproduction import figures, report
from rune_master.reproduction.matrix import RUNS_FILE, RunKey, plan, read_records, run_matrix
from rune_master.reproduction.statistics import cell_stats, comparisons, robot_comparisons

SCENARIOS = ("scenario3", "scenario4")
SETTINGS = ("thesis", "project")
ALGORITHMS = (1, 2)


def _finite(x: object) -> object:
    """NaN and infinities as null: JSON has neither."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return x


def analyse(records: Sequence[dict], out: Path) -> list[str]:
    """Statistics, table and figures of ``records`` into ``out``; the ``reproduce:`` lines."""
    cells = cell_stats(records)
    compared = comparisons(cells)
    robots = {pair: robot_comparisons(records, *pair, "time_to_goal_s") for pair in compared}
    out.mkdir(parents=True, exist_ok=True)
    (out / "statistics.json").write_text(
        json.dumps(_finite(report.as_json(cells, compared, robots)), indent=2) + "\n",
        encoding="utf-8")
    (out / "table.md").write_text(report.markdown(cells, compared, robots), encoding="utf-8")
    figures.draw_all(records, cells, out)
    return report.lines(cells, compared)


def reproduce(out: Path, scenarios_dir: Path, scenarios: Sequence[str] = SCENARIOS,
              settings: Sequence[str] = SETTINGS, seeds: Sequence[int] = range(1, 21),
              algorithms: Sequence[int] = ALGORITHMS, rune: Sequence[str] | None = None,
              on_run: Callable[[RunKey, dict, bool], None] = lambda k, r, reused: None
              ) -> list[str]:
    """Run what ``out/runs.jsonl`` lacks of the matrix, then :func:`analyse` every run it
    records (so matrices run into one folder in parts are analysed as one: ``algorithms``
    narrows a run to one algorithm's cells, the pairs are made up in the analysis)."""
    missing = [s for s in scenarios if not (scenarios_dir / s / "scenario.yaml").exists()]
    if missing:
        raise FileNotFoundError(f"{scenarios_dir}: no scenario folder {', '.join(missing)}")
    rune = rune or [sys.executable, "-m", "rune_master.cli"]
    keys = plan(scenarios, settings, algorithms, seeds)
    run_matrix(keys, out, scenarios_dir, rune, on_run)
    return analyse(read_records(out / RUNS_FILE), out)


def analyse_only(out: Path, runs: Path | None = None) -> list[str]:
    """:func:`analyse` of a ``runs.jsonl`` already made (default: ``out/runs.jsonl``)."""
    path = runs or out / RUNS_FILE
    records = read_records(path)
    if not records:
        raise FileNotFoundError(f"{path}: no run records")
    return analyse(records, out)


__all__ = ["analyse", "analyse_only", "reproduce"]
