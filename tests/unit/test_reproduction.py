"""Chapter 7's statistics (rune_master.reproduction): estimates, paired tests, the matrix's
records and resumption, the report's lines and tables, the figures, and the planner setting and
seed a run is given. The runs themselves are real in tests/integration/test_reproduce.py."""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest
from polling import wait_for
from rune_text import rune_definition

from robot.planner.expansive import PlannerParams
from rune_master.control.api_models import ExperimentCreate
from rune_master.control.testbed import read_experiment
from rune_master.reproduction import analyse, analyse_only, figures, report, reproduce
from rune_master.reproduction.matrix import (
    RUNS_FILE,
    RunKey,
    plan,
    read_records,
    record_of,
    run_matrix,
)
from rune_master.reproduction.statistics import (
    MEASURES,
    Cell,
    cell_stats,
    compare,
    comparisons,
    estimate,
    robot_comparisons,
    run_measures,
)
from runespace.scenario import Planner

# -- estimates and tests ---------------------------------------------------------------------


def test_estimate_is_the_mean_with_students_t_interval() -> None:
    e = estimate(range(1, 11))
    # t(0.975, 9) = 2.2622 (the tables); sd of 1…10 = 3.0277
    half = 2.2622 * 3.02765 / math.sqrt(10)
    assert e.n == 10 and e.mean == pytest.approx(5.5)
    assert e.lo == pytest.approx(5.5 - half, abs=1e-3) and e.hi == pytest.approx(5.5 + half,
                                                                                 abs=1e-3)


def test_estimate_of_one_value_or_none_has_no_interval() -> None:
    one, none = estimate([3.0]), estimate([])
    assert one.n == 1 and one.mean == 3.0 and math.isnan(one.lo) and one.text() == "3.00"
    assert none.n == 0 and math.isnan(none.mean) and none.text() == "–"
    assert estimate([1.0, math.nan, 3.0]).n == 2  # NaN (no plan made) is not a value


def test_paired_test_of_a_consistent_difference_is_significant() -> None:
    alg2 = {s: float(s % 7) for s in range(10)}
    alg1 = {s: v + 1 + s for s, v in alg2.items()}  # every difference positive, 1 … 10
    c = compare(alg1, alg2, "turns")
    assert c.pairs == 10 and c.difference.mean == pytest.approx(5.5)
    assert c.p_wilcoxon == pytest.approx(2 / 2 ** 10)  # exact: only the all-positive sign set
    assert 2e-4 < c.p_t < 4e-4  # t = 5.5 / (3.028 / √10) = 5.74 on 9 degrees of freedom


def test_paired_test_of_noise_is_not_significant() -> None:
    rng = np.random.default_rng(3)
    base = rng.normal(20, 5, 30)
    alg1 = {s: float(v + rng.normal(0, 1)) for s, v in enumerate(base)}
    alg2 = {s: float(v + rng.normal(0, 1)) for s, v in enumerate(base)}
    c = compare(alg1, alg2)
    assert c.p_wilcoxon > 0.05 and c.difference.lo < 0 < c.difference.hi
    assert 5 < c.alg1_lower < 25  # each algorithm lower in some of the 30 seeds


def test_pairs_are_the_seeds_both_algorithms_completed() -> None:
    c = compare({1: 3.0, 2: 4.0, 3: 9.0}, {2: 1.0, 3: 2.0, 4: 0.0})
    assert c.pairs == 2 and c.difference.mean == pytest.approx(5.0) and c.alg1_lower == 0
    assert compare({1: 1.0}, {1: 2.0}).pairs == 1 and math.isnan(compare({1: 1.0}, {1: 2.0}).p)
    same = compare({1: 2.0, 2: 5.0}, {1: 2.0, 2: 5.0})
    assert same.p == 1.0 and same.p_t == 1.0  # no difference at all: no evidence of one


# -- records ---------------------------------------------------------------------------------


def robot(i: int, waiting: float, turns: int, time: float, ideal: float = 10.0,
          arrived: bool = True) -> dict:
    return {"id": f"rb{i:02d}", "arrived": arrived, "time_to_goal_s": time if arrived else None,
            "ideal_s": ideal, "waiting_s": waiting, "turns": turns, "replans": 1,
            "plan_failures": 0, "plan_ms_p50": 2.0 * i, "path_m": 5.0, "straight_m": 5.0}


def record(scenario: str, setting: str, algorithm: int, seed: int, robots: list[dict],
           state: str = "stopped") -> dict:
    key = RunKey(Cell(scenario, setting, algorithm), seed)
    return {"name": key.name, "scenario": scenario, "setting": setting, "algorithm": algorithm,
            "seed": seed, "state": state, "why": "done", "collisions": 0,
            "arrived": sum(r["arrived"] for r in robots), "robot_count": len(robots),
            "robots": robots}


def test_measures_of_a_complete_run() -> None:
    m = run_measures(record("s", "thesis", 1, 1, [robot(1, 2.0, 3, 12.0), robot(2, 0.5, 1, 10.0)]))
    assert m == {"wait_s": 2.5, "turns": 4.0, "time_ratio": pytest.approx(1.1), "path_ratio": 1.0,
                 "replans": 2.0, "plan_ms": 3.0}


def test_a_run_not_every_robot_finished_has_no_measures_and_is_counted() -> None:
    late = record("s", "thesis", 1, 1, [robot(1, 2.0, 3, 12.0), robot(2, 9.0, 1, 0, arrived=False)])
    failed = record("s", "thesis", 1, 2, [], state="failed")
    good = record("s", "thesis", 1, 3, [robot(1, 1.0, 1, 11.0)])
    assert run_measures(late) is None and run_measures(failed) is None
    stats = cell_stats([late, failed, good])[Cell("s", "thesis", 1)]
    assert (stats.runs, stats.complete, stats.incomplete, stats.failed) == (3, 1, 1, 1)
    assert list(stats.measures) == [3]


def test_the_matrix_goes_scenario_seed_setting_algorithm() -> None:
    keys = plan(["a", "b"], ["thesis", "project"], [1, 2], [1, 2])
    assert [k.name for k in keys[:5]] == [
        "a-thesis-alg1-seed001", "a-thesis-alg2-seed001", "a-project-alg1-seed001",
        "a-project-alg2-seed001", "a-thesis-alg1-seed002"]
    assert len(keys) == 16 and keys[8].cell.scenario == "b"


def test_records_file_keeps_the_last_record_of_a_run_and_skips_a_torn_line(tmp_path) -> None:
    path = tmp_path / RUNS_FILE
    first = record("s", "thesis", 1, 1, [], state="failed")
    again = record("s", "thesis", 1, 1, [robot(1, 0, 0, 10.0)])
    path.write_text(json.dumps(first) + "\n" + json.dumps(again) + "\n{\"name\": \"torn")
    assert read_records(path) == [again]
    assert read_records(tmp_path / "none.jsonl") == []


def test_record_of_a_run_that_left_no_results_folder_is_a_failure(tmp_path) -> None:
    key = RunKey(Cell("s", "thesis", 1), 4)
    r = record_of(key, tmp_path, 3.0, 1)
    assert r["state"] == "failed" and "no results folder" in r["why"] and r["robots"] == []
    (tmp_path / "s-1").mkdir()
    (tmp_path / "s-1" / "run.json").write_text(json.dumps({"state": "failed", "why": "boom"}))
    r = record_of(key, tmp_path, 3.0, 1)
    assert r["state"] == "failed" and r["why"] == "no summary.json (boom)"


FAKE_RUNE = r'''
import json, sys
from pathlib import Path
args = sys.argv[1:]
opt = lambda name: args[args.index(name) + 1]
seed, out = int(opt("--seed")), Path(opt("--results"))
calls = Path(sys.argv[0]).with_suffix(".calls")
calls.open("a").write(" ".join(args) + "\n")
if seed == 2 and opt("--algorithm") == "2":
    sys.exit(1)  # leaves nothing: a run that could not start
folder = out / "s-20261218"
folder.mkdir(parents=True)
(folder / "run.json").write_text(json.dumps({"state": "stopped", "why": "arrived"}))
robots = [{"id": "rb01", "arrived": True, "time_to_goal_s": 10.0 + seed, "ideal_s": 10.0,
           "waiting_s": float(seed), "turns": seed + int(opt("--algorithm")), "replans": 0,
           "plan_ms_p50": 1.0, "path_m": 5.0, "straight_m": 5.0}]
(folder / "summary.json").write_text(json.dumps({"steps": 9, "collisions": 0, "arrived": 1,
                                                 "application": {"delivery": 0.9},
                                                 "robot_count": 1, "robots": robots}))
'''


def test_the_matrix_resumes_from_its_records(tmp_path) -> None:
    """Stands in for ``rune run`` (the real one runs in tests/integration/test_reproduce.py)
    to check what the driver asks for and what it keeps."""
    fake = tmp_path / "fake_rune.py"
    fake.write_text(FAKE_RUNE)
    (tmp_path / "scenarios" / "s").mkdir(parents=True)
    out = tmp_path / "out"
    keys = plan(["s"], ["thesis"], [1, 2], [1, 2])
    seen = []
    records = run_matrix(keys[:3], out, tmp_path / "scenarios", [sys.executable, str(fake)],
                         lambda key, rec, reused: seen.append((key.name, reused)))
    assert [r["state"] for r in records] == ["stopped", "stopped", "stopped"]
    assert (out / "runs" / "s-thesis-alg1-seed001" / "rune-run.log").exists()
    assert records[0]["results"] == "runs/s-thesis-alg1-seed001/s-20261218"  # within out
    assert records[0]["delivery"] == 0.9  # what the channel let through, to see a deaf run
    calls = fake.with_suffix(".calls").read_text().splitlines()
    assert calls[0].split()[:2] == ["run", str(tmp_path / "scenarios" / "s")]
    assert "--mode fast --algorithm 1 --planner thesis --seed 1" in calls[0]
    # a run folder cut off before its record is run again from scratch
    (out / "runs" / "s-thesis-alg2-seed002" / "half-done").mkdir(parents=True)
    seen.clear()
    records = run_matrix(keys, out, tmp_path / "scenarios", [sys.executable, str(fake)],
                         lambda key, rec, reused: seen.append((key.name, reused)))
    assert [reused for _, reused in seen] == [True, True, True, False]
    assert len(fake.with_suffix(".calls").read_text().splitlines()) == 4
    assert records[3]["state"] == "failed" and records[3]["exit_code"] == 1
    assert not (out / "runs" / "s-thesis-alg2-seed002" / "half-done").exists()
    assert len(read_records(out / RUNS_FILE)) == 4
    stats = cell_stats(records)
    assert stats[Cell("s", "thesis", 2)].failed == 1
    assert comparisons(stats)[("s", "thesis")]["turns"].pairs == 1


def test_one_algorithms_cells_run_alone_and_pair_with_the_others_records(tmp_path) -> None:
    fake = tmp_path / "fake_rune.py"
    fake.write_text(FAKE_RUNE)
    (tmp_path / "scenarios" / "s").mkdir(parents=True)
    (tmp_path / "scenarios" / "s" / "scenario.yaml").write_text("{}")
    out = tmp_path / "out"
    rune = [sys.executable, str(fake)]
    reproduce(out, tmp_path / "scenarios", ["s"], ["project"], [1, 3], [2], rune)
    calls = fake.with_suffix(".calls").read_text().splitlines()
    assert len(calls) == 2 and all("--algorithm 2" in c for c in calls)
    lines = reproduce(out, tmp_path / "scenarios", ["s"], ["project"], [1, 3], [1], rune)
    assert len(fake.with_suffix(".calls").read_text().splitlines()) == 4
    assert lines == ["reproduce: scenario=s setting=project seeds=2 alg1_turns=3.0 "
                     "alg2_turns=4.0 alg1_wait_s=2.00 alg2_wait_s=2.00 p_turns=0.5 p_wait=1"]


# -- report and figures ----------------------------------------------------------------------


def synthetic(seeds: int = 6) -> list[dict]:
    """Algorithm 1 turning more and waiting longer than Algorithm 2 on every seed."""
    rng = np.random.default_rng(1)
    out = []
    for seed in range(1, seeds + 1):
        for setting in ("thesis", "project"):
            for a in (1, 2):
                extra = 3 if (a == 1 and setting == "thesis") else 0
                out.append(record("scen", setting, a, seed, [
                    robot(i, float(rng.uniform(0, 2)) + extra, int(rng.integers(0, 4)) + extra,
                          10.0 + i + extra) for i in range(1, 5)]))
    return out


def test_report_lines_and_tables(tmp_path) -> None:
    records = synthetic()
    cells = cell_stats(records)
    compared = comparisons(cells)
    lines = report.lines(cells, compared)
    assert len(lines) == 2
    thesis = next(line for line in lines if "setting=thesis" in line)
    fields = dict(part.split("=") for part in thesis.removeprefix("reproduce: ").split())
    assert list(fields) == ["scenario", "setting", "seeds", "alg1_turns", "alg2_turns",
                            "alg1_wait_s", "alg2_wait_s", "p_turns", "p_wait"]
    assert fields["seeds"] == "6"
    assert float(fields["alg1_turns"]) > float(fields["alg2_turns"]) + 10
    assert float(fields["p_turns"]) < 0.05 and float(fields["p_wait"]) < 0.05
    table = report.markdown(cells, compared)
    assert "| scen | thesis | 1 | 6 | 6 | 0 | 0 | 0 |" in table
    assert table.count("\n| scen |") == 4 + 2 * len(MEASURES)
    by_robot = {pair: robot_comparisons(records, *pair, "time_to_goal_s") for pair in compared}
    # algorithm 1 under the thesis setting takes 3 s longer for every robot on every seed
    thesis_robots = by_robot[("scen", "thesis")]
    assert sorted(thesis_robots) == ["rb01", "rb02", "rb03", "rb04"]
    assert all(c.pairs == 6 and c.difference.mean == pytest.approx(3.0)
               for c in thesis_robots.values())
    table = report.markdown(cells, compared, by_robot)
    assert "Time to goal robot by robot, scen, planner thesis" in table
    assert "| rb01 | 6 | 3.00 [3.00, 3.00] | 0.0312 | 0 |" in table  # 2 / 2⁶: exact


def test_a_setting_with_one_algorithms_runs_only_still_has_its_line() -> None:
    records = [r for r in synthetic() if not (r["setting"] == "thesis" and r["algorithm"] == 1)]
    cells = cell_stats(records)
    lines = report.lines(cells, comparisons(cells))
    thesis = next(line for line in lines if "setting=thesis" in line)
    fields = dict(part.split("=") for part in thesis.removeprefix("reproduce: ").split())
    assert fields["seeds"] == "0" and fields["alg1_turns"] == "none"
    assert float(fields["alg2_turns"]) > 0 and fields["p_turns"] == fields["p_wait"] == "none"
    assert len(lines) == 2


def test_analyse_writes_statistics_table_and_figures(tmp_path) -> None:
    records = synthetic()
    records.append(record("scen", "thesis", 2, 7, [], state="failed"))
    lines = analyse(records, tmp_path)
    stats = json.loads((tmp_path / "statistics.json").read_text())
    cell = next(c for c in stats["cells"] if c["setting"] == "thesis" and c["algorithm"] == 2)
    assert cell["runs"] == 7 and cell["failed"] == 1 and cell["measures"]["turns"]["n"] == 6
    lo, hi = cell["measures"]["turns"]["ci95"]
    assert lo <= cell["measures"]["turns"]["mean"] <= hi
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert names == sorted(["fig7_1-scen-thesis.png", "fig7_2-scen-thesis.png",
                            "fig7_3-scen-thesis.png", "fig7_1-scen-project.png",
                            "fig7_2-scen-project.png", "fig7_3-scen-project.png",
                            "totals-scen.png"])
    assert all((tmp_path / n).stat().st_size > 10_000 for n in names)
    assert any("setting=thesis" in line for line in lines)
    # the same from the records file alone
    (tmp_path / "again").mkdir()
    (tmp_path / "again" / RUNS_FILE).write_text("".join(json.dumps(r) + "\n" for r in records))
    assert analyse_only(tmp_path / "again") == lines
    with pytest.raises(FileNotFoundError, match="no run records"):
        analyse_only(tmp_path / "empty")


def test_figure_draws_the_spread_of_every_seed(tmp_path, monkeypatch) -> None:
    """Each robot's bar gets one dot per complete run."""
    dots: list[int] = []
    real = figures.plt.Axes.scatter

    def count(self, x, y, *args, **kwargs):
        dots.append(len(y))
        return real(self, x, y, *args, **kwargs)

    monkeypatch.setattr(figures.plt.Axes, "scatter", count)
    figures.time_to_goal(synthetic(5), "scen", "thesis", tmp_path / "f.png")
    assert dots == [5] * 8  # 4 robots × 2 algorithms


# -- the setting and the seed a run is given -------------------------------------------------


def test_thesis_setting_switches_the_projects_additions_off() -> None:
    thesis = PlannerParams.of(Planner(1, 10, 0.5, 5.0, 10.0, 0.2, "thesis"))
    project = PlannerParams.of(Planner(1, 10, 0.5, 5.0, 10.0, 0.2))
    assert thesis == PlannerParams.thesis(K=10, D_max=5.0, t=0.2, algorithm=1)
    assert (thesis.goal_bias, thesis.greedy, thesis.shortcut, thesis.patience) == (0, 0, False,
                                                                                 None)
    assert project.goal_bias > 0 and project.shortcut and project.K == thesis.K == 10


SCENARIO = """
name: pair
environment: {preset: indoor}
seed: 5
planner: {algorithm: 1}
robots:
  - {id: rb01, priority: 1, source: [0.0, 0.0], destination: [30.0, 0.0]}
"""


def test_a_run_is_given_its_setting_and_seed() -> None:
    definition = rune_definition({"rb01": "local"}, [])
    plain = read_experiment(ExperimentCreate(scenario_text=SCENARIO, definition_text=definition))
    assert (plain.scenario.seed, plain.scenario.planner.setting) == (5, "project")
    given = read_experiment(ExperimentCreate(scenario_text=SCENARIO, definition_text=definition,
                                             seed=17, planner_setting="thesis", algorithm=2))
    assert given.scenario.seed == 17 and given.scenario.planner.setting == "thesis"
    assert given.scenario.planner.algorithm == 2
    wire = given.scenario.to_json()
    assert wire["planner"]["setting"] == "thesis"
    assert type(given.scenario).from_json(wire) == given.scenario
    zero = read_experiment(ExperimentCreate(scenario_text=SCENARIO, definition_text=definition,
                                            seed=0))
    assert zero.scenario.seed == 0  # 0 is a seed, not "no seed"


SLOW_RUNE = r'''
import signal, sys, time
from pathlib import Path
marker = Path(sys.argv[0]).with_suffix(".torn-down")
def stop(*_):
    time.sleep(0.5)  # a teardown takes a while (the fake's, not a wait): the driver must wait
    marker.write_text("yes")
    sys.exit(1)
signal.signal(signal.SIGINT, stop)
Path(sys.argv[0]).with_suffix(".started").write_text("yes")
time.sleep(60)  # the run, going on until its Ctrl-C comes
'''

DRIVER = '''
import sys
from pathlib import Path
from rune_master.reproduction.matrix import plan, run_matrix
tmp = Path(sys.argv[1])
run_matrix(plan(["s"], ["thesis"], [1], [1]), tmp / "out", tmp, [sys.executable, sys.argv[2]])
'''


def test_ctrl_c_lets_the_run_tear_down_and_records_nothing(tmp_path) -> None:
    import os
    import signal
    import subprocess

    fake = tmp_path / "slow_rune.py"
    fake.write_text(SLOW_RUNE)
    driver = subprocess.Popen([sys.executable, "-c", DRIVER, str(tmp_path), str(fake)])
    started = fake.with_suffix(".started")
    wait_for(lambda: started.exists() or driver.poll() is not None, 30, "the run to start")
    assert started.exists(), f"the driver ended first (rc {driver.returncode})"
    os.kill(driver.pid, signal.SIGINT)  # to the driver only: it must pass it on and wait
    assert driver.wait(30) != 0
    assert fake.with_suffix(".torn-down").read_text() == "yes"
    assert read_records(tmp_path / "out" / RUNS_FILE) == []


def test_the_command_names_what_is_missing(tmp_path, capsys) -> None:
    from rune_master.cli import main

    assert main(["reproduce", "--analyse-only", "--out", str(tmp_path)]) == 2
    assert f"{tmp_path}/runs.jsonl: no run records" in capsys.readouterr().err
    assert main(["reproduce", "--scenarios", "nope", "--scenarios-dir", str(tmp_path),
                 "--out", str(tmp_path / "out")]) == 2
    assert "no scenario folder nope" in capsys.readouterr().err
    records = synthetic(3)
    (tmp_path / RUNS_FILE).write_text("".join(json.dumps(r) + "\n" for r in records))
    assert main(["reproduce", "--analyse-only", "--out", str(tmp_path)]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith(
        "reproduce: scenario=scen setting=project seeds=3 ")
