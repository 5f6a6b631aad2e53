"""Chapter 7's numbers over many seeds: per-run measures, their spread, and Algorithm 1 against 2.

A run's measures (:func:`run_measures`) are the thesis' own, summed or averaged over its robots
(:mod:`rune_master.results.summary` gives them per robot): total waiting time and total turns
(Figures 7.2/7.3), time to goal ÷ ideal averaged over the robots (Figure 7.1), path length ÷
straight line (section 6.2.2: Algorithm 2's trajectories "tend to go through linear"), re-plans,
and the median planning time (wall time: the budget is CPU time, and robots share the cores).
They are defined for a *complete* run only — it stopped (did not fail) and every robot arrived
— because waiting and time to goal of a robot that never arrived are cut off by the time limit,
not measured. Incomplete and failed runs are counted in their cell, never silently dropped
(:class:`CellStats`).

A cell (scenario × planner setting × algorithm) gets, for each measure, the mean over its
complete runs and a 95 % confidence interval from Student's t (:func:`estimate`). Algorithm 1
and Algorithm 2 are paired by seed — the same seed draws the same shadowing and seeds both
planners alike — and compared on the seeds where both runs are complete (:func:`compare`): the
mean difference (1 − 2) with its t interval, the Wilcoxon signed-rank test (the headline
``p``: turns are counts and waiting times are skewed, so no normality is assumed) and the paired
t-test beside it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

#: The measures of a run: name → (what it is, for tables and axes).
MEASURES: dict[str, str] = {
    "wait_s": "total waiting time (s)",
    "turns": "total turns",
    "time_ratio": "time to goal ÷ ideal (mean over robots)",
    "path_ratio": "path length ÷ straight line (mean over robots)",
    "replans": "total re-plans",
    "plan_ms": "planning time per plan, median over robots (ms)",
}
CONFIDENCE = 0.95
#: Tables and figures put the thesis' own planner first.
SETTING_ORDER = ("thesis", "project")


def complete(record: Mapping) -> bool:
    """A run that stopped with every robot arrived."""
    return (record.get("state") == "stopped" and bool(record.get("robots"))
            and all(r.get("arrived") for r in record["robots"]))


def run_measures(record: Mapping) -> dict[str, float] | None:
    """The measures of one run's record (see :mod:`.matrix`); None unless it is complete."""
    if not complete(record):
        return None
    robots = record["robots"]
    plan_ms = [r["plan_ms_p50"] for r in robots if r.get("plan_ms_p50") is not None]
    return {
        "wait_s": float(sum(r["waiting_s"] for r in robots)),
        "turns": float(sum(r["turns"] for r in robots)),
        "time_ratio": float(np.mean([r["time_to_goal_s"] / r["ideal_s"] for r in robots
                                     if r["ideal_s"] > 0])),
        "path_ratio": float(np.mean([r["path_m"] / r["straight_m"] for r in robots
                                     if r["straight_m"] > 0])),
        "replans": float(sum(r["replans"] for r in robots)),
        "plan_ms": float(np.median(plan_ms)) if plan_ms else math.nan,
    }


@dataclass(frozen=True)
class Estimate:
    """Mean of ``n`` values with its two-sided t confidence interval (NaN bounds when n < 2)."""

    n: int
    mean: float
    lo: float
    hi: float
    sd: float

    def text(self, digits: int = 2) -> str:
        if self.n == 0:
            return "–"
        if math.isnan(self.lo):
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"


def estimate(values: Iterable[float], confidence: float = CONFIDENCE) -> Estimate:
    v = np.asarray([x for x in values if not math.isnan(x)], dtype=float)
    if v.size == 0:
        return Estimate(0, math.nan, math.nan, math.nan, math.nan)
    mean = float(v.mean())
    if v.size < 2:
        return Estimate(1, mean, math.nan, math.nan, math.nan)
    sd = float(v.std(ddof=1))
    half = float(stats.t.ppf(0.5 + confidence / 2, v.size - 1)) * sd / math.sqrt(v.size)
    return Estimate(int(v.size), mean, mean - half, mean + half, sd)


@dataclass(frozen=True)
class Comparison:
    """Algorithm 1 against Algorithm 2 on one measure, paired by seed."""

    measure: str
    pairs: int
    difference: Estimate  # of (alg 1 − alg 2)
    p_wilcoxon: float
    p_t: float
    alg1_lower: int = 0  # pairs in which Algorithm 1's value is the lower one

    @property
    def p(self) -> float:
        return self.p_wilcoxon


def compare(alg1: Mapping[int, float], alg2: Mapping[int, float], measure: str = ""
            ) -> Comparison:
    """Paired tests over the seeds both mappings hold; p is 1 when every pair is equal (no
    evidence of a difference) and NaN with fewer than two pairs."""
    seeds = sorted(set(alg1) & set(alg2))
    a = np.array([alg1[s] for s in seeds], dtype=float)
    b = np.array([alg2[s] for s in seeds], dtype=float)
    d = a - b
    diff, lower = estimate(d), int(np.sum(d < 0))
    if len(seeds) < 2:
        return Comparison(measure, len(seeds), diff, math.nan, math.nan, lower)
    if not np.any(d != 0):
        return Comparison(measure, len(seeds), diff, 1.0, 1.0, lower)
    p_w = float(stats.wilcoxon(a, b).pvalue)
    p_t = float(stats.ttest_rel(a, b).pvalue) if np.std(d) > 0 else 0.0
    return Comparison(measure, len(seeds), diff, p_w, p_t, lower)


@dataclass(frozen=True)
class Cell:
    """One cell of the matrix: a scenario under one planner setting with one algorithm."""

    scenario: str
    setting: str
    algorithm: int

    @property
    def label(self) -> str:
        return f"{self.scenario} {self.setting} alg{self.algorithm}"


def cell_of(record: Mapping) -> Cell:
    return Cell(record["scenario"], record["setting"], int(record["algorithm"]))


@dataclass
class CellStats:
    cell: Cell
    runs: int = 0
    complete: int = 0
    failed: int = 0  # the run itself failed (state failed: a space or the Map Manager lost)
    incomplete: int = 0  # stopped, but not every robot arrived (the time limit)
    collisions: int = 0
    measures: dict[int, dict[str, float]] = field(default_factory=dict)  # seed → measures

    def estimate(self, measure: str) -> Estimate:
        return estimate(m[measure] for m in self.measures.values())

    def values(self, measure: str) -> dict[int, float]:
        return {seed: m[measure] for seed, m in self.measures.items()}


def cell_stats(records: Sequence[Mapping]) -> dict[Cell, CellStats]:
    cells: dict[Cell, CellStats] = {}
    for r in records:
        c = cells.setdefault(cell_of(r), CellStats(cell_of(r)))
        c.runs += 1
        c.collisions += int(r.get("collisions") or 0)
        measures = run_measures(r)
        if measures is not None:
            c.complete += 1
            c.measures[int(r["seed"])] = measures
        elif r.get("state") == "stopped":
            c.incomplete += 1
        else:
            c.failed += 1
    def order(cell: Cell) -> tuple:
        rank = SETTING_ORDER.index(cell.setting) if cell.setting in SETTING_ORDER else 99
        return cell.scenario, rank, cell.setting, cell.algorithm

    return {c: cells[c] for c in sorted(cells, key=order)}


def comparisons(cells: Mapping[Cell, CellStats]) -> dict[tuple[str, str], dict[str, Comparison]]:
    """(scenario, setting) → measure → Algorithm 1 against Algorithm 2."""
    out: dict[tuple[str, str], dict[str, Comparison]] = {}
    for cell, one in cells.items():
        if cell.algorithm != 1:
            continue
        two = cells.get(Cell(cell.scenario, cell.setting, 2))
        if two is None:
            continue
        out[(cell.scenario, cell.setting)] = {
            m: compare(one.values(m), two.values(m), m) for m in MEASURES}
    return out


def robot_comparisons(records: Sequence[Mapping], scenario: str, setting: str, key: str
                      ) -> dict[str, Comparison]:
    """Robot id → Algorithm 1 against Algorithm 2 on one per-robot field, paired by seed over
    the runs both completed (Figure 7.1 robot by robot)."""
    by_alg: dict[int, dict[str, dict[int, float]]] = {1: {}, 2: {}}
    for r in records:
        if r["scenario"] == scenario and r["setting"] == setting and complete(r):
            for robot in r["robots"]:
                by_alg[int(r["algorithm"])].setdefault(robot["id"], {})[int(r["seed"])] = float(
                    robot[key])
    return {i: compare(by_alg[1][i], by_alg[2].get(i, {}), key) for i in by_alg[1]}


def per_robot(records: Sequence[Mapping], key: str) -> dict[str, list[float]]:
    """Robot id → one value of ``key`` (a per-robot field of the summary) per complete run."""
    out: dict[str, list[float]] = {}
    for r in records:
        if complete(r):
            for robot in r["robots"]:
                out.setdefault(robot["id"], []).append(float(robot[key]))
    return out
