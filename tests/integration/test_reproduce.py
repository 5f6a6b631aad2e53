"""``rune reproduce`` for real: the user's command, real runs one after another, then statistics.

Scenario 3 (ten robots, the thesis' Figures 7.1-7.3) under the thesis' planner setting, two
seeds, both algorithms: four real runs in fast mode. Every run is recorded complete with its
setting and seed, the setting reaches the robots in their containers (section 3.2 as written
stops early only on the ideal path, which Connection1 hardly ever finds: Algorithm 1's plans
spend their whole CPU budget), the seed reaches the run, the statistics pair the two seeds,
the figures are drawn, and a second call runs nothing (it resumes from runs.jsonl).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from runespace.logs import read_jsonl

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow,
              pytest.mark.usefixtures("robot_image", "root_user")]


def reproduce(out: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rune_master.cli", "reproduce", "--scenarios", "scenario3",
         "--settings", "thesis", "--seeds", "2", "--out", str(out),
         "--scenarios-dir", str(ROOT / "scenarios")],
        capture_output=True, text=True, timeout=900, check=False)


def test_reproduce_runs_the_matrix_pairs_the_seeds_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "reproduce"
    done = reproduce(out)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    records = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert sorted((r["algorithm"], r["seed"]) for r in records) == [(1, 1), (1, 2), (2, 1),
                                                                    (2, 2)]
    for r in records:
        assert r["state"] == "stopped" and r["arrived"] == 10 and r["collisions"] == 0, r
        run = json.loads((out / r["results"] / "run.json").read_text())
        assert (run["planner_setting"], run["seed"], run["algorithm"]) == (
            "thesis", r["seed"], r["algorithm"])
        scenario = json.loads((out / r["results"] / "scenario.json").read_text())
        budget_ms = scenario["planner"]["t"] * 1000.0
        for rb in (f"rb{i:02d}" for i in range(1, 11)):
            log = next((out / r["results"] / "logs").glob(f"*/{rb}/**/*.jsonl"))
            plans = [e["cpu_ms"] for e in read_jsonl(log)
                     if e.get("event") == "step" and "plan_ms" in e]
            assert plans, f"{rb} never planned"
            if r["algorithm"] == 1:  # the project's early stops would end most well before
                assert sorted(plans)[len(plans) // 2] >= 0.95 * budget_ms, (rb, plans)

    last = done.stdout.strip().splitlines()[-1]
    assert last.startswith("reproduce: scenario=scenario3 setting=thesis seeds=2 alg1_turns=")
    fields = dict(part.split("=") for part in last.removeprefix("reproduce: ").split())
    by = {(r["algorithm"], r["seed"]): r for r in records}
    turns1 = [sum(rb["turns"] for rb in by[(1, s)]["robots"]) for s in (1, 2)]
    assert float(fields["alg1_turns"]) == pytest.approx(sum(turns1) / 2, abs=0.05)
    stats = json.loads((out / "statistics.json").read_text())
    assert stats["comparisons"][0]["measures"]["turns"]["pairs"] == 2
    for figure in ("fig7_1", "fig7_2", "fig7_3"):
        assert (out / f"{figure}-scenario3-thesis.png").stat().st_size > 10_000
    assert "| scenario3 | thesis | 1 | 2 | 2 | 0 | 0 | 0 |" in (out / "table.md").read_text()

    again = reproduce(out)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "0 runs in" in again.stdout and "(4 kept from" in again.stdout
    assert again.stdout.strip().splitlines()[-1] == last
