"""The reproduction in words: ``statistics.json``, a Markdown table, and the ``reproduce:`` lines.

One ``reproduce:`` line per scenario and setting (the last lines ``rune reproduce`` prints)::

    reproduce: scenario=… setting=… seeds=… alg1_turns=… alg2_turns=… alg1_wait_s=…
               alg2_wait_s=… p_turns=… p_wait=…

``seeds`` is the number of seeds both algorithms completed (the pairs the tests use); the values
are means over each algorithm's complete runs; ``p_*`` are Wilcoxon signed-rank p-values of
Algorithm 1 against Algorithm 2 on those pairs (:mod:`.statistics`). A scenario and setting
with one algorithm's runs only still has its line: the other's fields, and the p-values, are
``none`` and ``seeds`` is 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from rune_master.reproduction.statistics import (
    MEASURES,
    Cell,
    CellStats,
    Comparison,
    Estimate,
)

#: Decimal places of a measure in the tables (2 unless said).
DIGITS = {"time_ratio": 3, "path_ratio": 3}
#: Robot-by-robot tables only for scenarios this small (Figure 7.1 is scenario 3's ten robots).
ROBOT_TABLE_MAX = 12


def _num(x: float, digits: int = 2) -> str:
    return "nan" if math.isnan(x) else f"{x:.{digits}f}"


def _p(p: float) -> str:
    return "nan" if math.isnan(p) else f"{p:.3g}"


def _mean(cell: CellStats | None, measure: str, digits: int = 2) -> str:
    return "none" if cell is None else _num(cell.estimate(measure).mean, digits)


def lines(cells: Mapping[Cell, CellStats],
          comparisons: Mapping[tuple[str, str], Mapping[str, Comparison]]) -> list[str]:
    out = []
    pairs = list(dict.fromkeys((c.scenario, c.setting) for c in cells))  # in the cells' order
    for scenario, setting in pairs:
        one, two = cells.get(Cell(scenario, setting, 1)), cells.get(Cell(scenario, setting, 2))
        compared = comparisons.get((scenario, setting))
        p = {m: "none" if compared is None else _p(compared[m].p) for m in ("turns", "wait_s")}
        out.append(
            f"reproduce: scenario={scenario} setting={setting} "
            f"seeds={compared['turns'].pairs if compared else 0} "
            f"alg1_turns={_mean(one, 'turns', 1)} alg2_turns={_mean(two, 'turns', 1)} "
            f"alg1_wait_s={_mean(one, 'wait_s')} alg2_wait_s={_mean(two, 'wait_s')} "
            f"p_turns={p['turns']} p_wait={p['wait_s']}")
    return out


def _estimate_json(e: Estimate) -> dict:
    return {"n": e.n, "mean": e.mean, "ci95": [e.lo, e.hi], "sd": e.sd}


def _comparison_json(c: Comparison) -> dict:
    return {"pairs": c.pairs, "alg1_minus_alg2": _estimate_json(c.difference),
            "alg1_lower": c.alg1_lower, "p_wilcoxon": c.p_wilcoxon, "p_t": c.p_t}


def as_json(cells: Mapping[Cell, CellStats],
            comparisons: Mapping[tuple[str, str], Mapping[str, Comparison]],
            robots: Mapping[tuple[str, str], Mapping[str, Comparison]] | None = None) -> dict:
    """``statistics.json`` (the caller writes NaN as null)."""
    return {
        "cells": [{"scenario": c.scenario, "setting": c.setting, "algorithm": c.algorithm,
                   "runs": s.runs, "complete": s.complete, "incomplete": s.incomplete,
                   "failed": s.failed, "collisions": s.collisions,
                   "measures": {m: _estimate_json(s.estimate(m)) for m in MEASURES}}
                  for c, s in cells.items()],
        "comparisons": [{"scenario": scenario, "setting": setting,
                         "measures": {m: _comparison_json(c) for m, c in by_measure.items()}}
                        for (scenario, setting), by_measure in comparisons.items()],
        "time_to_goal_by_robot": [
            {"scenario": scenario, "setting": setting,
             "robots": {i: _comparison_json(c) for i, c in by_robot.items()}}
            for (scenario, setting), by_robot in (robots or {}).items()],
    }


def markdown(cells: Mapping[Cell, CellStats],
             comparisons: Mapping[tuple[str, str], Mapping[str, Comparison]],
             robots: Mapping[tuple[str, str], Mapping[str, Comparison]] | None = None) -> str:
    """Every cell's means with 95 % intervals, the paired comparisons, and for small scenarios
    the time to goal robot by robot (``robots``: (scenario, setting) → robot → comparison)."""
    rows = ["| scenario | setting | alg | runs | complete | incomplete | failed | collisions | "
            + " | ".join(MEASURES) + " |",
            "|" + "---|" * (8 + len(MEASURES))]
    for c, s in cells.items():
        rows.append(f"| {c.scenario} | {c.setting} | {c.algorithm} | {s.runs} | {s.complete} | "
                    f"{s.incomplete} | {s.failed} | {s.collisions} | "
                    + " | ".join(s.estimate(m).text(DIGITS.get(m, 2)) for m in MEASURES)
                    + " |")
    rows += ["", "| scenario | setting | measure | pairs | alg 1 − alg 2 (95 % CI) | "
             "p (Wilcoxon) | p (paired t) |", "|---|---|---|---|---|---|---|"]
    for (scenario, setting), by_measure in comparisons.items():
        for m, comp in by_measure.items():
            rows.append(f"| {scenario} | {setting} | {m} | {comp.pairs} | "
                        f"{comp.difference.text(DIGITS.get(m, 2))} | "
                        f"{_p(comp.p_wilcoxon)} | {_p(comp.p_t)} |")
    for (scenario, setting), by_robot in (robots or {}).items():
        if len(by_robot) > ROBOT_TABLE_MAX:
            continue
        rows += ["", f"Time to goal robot by robot, {scenario}, planner {setting} "
                 "(alg 1 − alg 2, s):", "",
                 "| robot | pairs | alg 1 − alg 2 (95 % CI) | p (Wilcoxon) | "
                 "seeds alg 1 faster |", "|---|---|---|---|---|"]
        rows += [f"| {robot} | {c.pairs} | {c.difference.text()} | {_p(c.p)} | "
                 f"{c.alg1_lower} |" for robot, c in by_robot.items()]
    return "\n".join(rows) + "\n"
