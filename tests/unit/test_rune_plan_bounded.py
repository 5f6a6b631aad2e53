"""``rune plan`` ends within its time limit, whatever the scenario asks of the planner.

Validation bounds a plan's budget (``planner.t`` ≤ 5 s); ``rune plan`` tries each robot up to
20 times, so a goal nobody can reach cost 20 budgets per robot. The time limit (wall time,
checked between attempts) bounds the whole: past it, the robots left are said not planned.
"""

from __future__ import annotations

import time
from pathlib import Path

from rune_master.cli import main

WALLED_IN = """\
environment: {preset: outdoor}
obstacles:  # a ring of discs around rb01's goal: no way in
""" + "".join(f"  - {{id: o{i}, radius: 1.0, position: [{10 + 2.9 * c:.3f}, {2.9 * s:.3f}]}}\n"
              for i, (c, s) in enumerate([(1, 0), (0.707, 0.707), (0, 1), (-0.707, 0.707),
                                          (-1, 0), (-0.707, -0.707), (0, -1), (0.707, -0.707)])
              ) + """\
robots:
  - {id: rb01, priority: 1, source: [0, 0], destination: [10, 0]}
  - {id: rb02, priority: 2, source: [0, 8], destination: [5, 20]}
  - {id: rb03, priority: 0, source: [0, -8], destination: [5, -20]}
planner: {t: 0.5}
"""


def test_rune_plan_stops_at_its_time_limit_and_says_who_was_not_planned(tmp_path: Path,
                                                                        capfd) -> None:
    scenario = tmp_path / "scenario.yaml"
    scenario.write_text(WALLED_IN)
    t0 = time.monotonic()
    assert main(["plan", str(scenario), "--time-limit", "2"]) == 1
    took = time.monotonic() - t0
    # the limit, one attempt's budget past it (CPU time, so more wall time on a busy machine),
    # and the interpreter's start: far below 20 attempts × 0.5 s for rb01 alone
    assert took < 2 + 4 * 0.5 + 3, took
    lines = capfd.readouterr().out.splitlines()
    assert lines[0].startswith("rb02 (priority 2): arrives at")
    assert lines[1].startswith("rb01 (priority 1): no path in ")
    assert lines[1].endswith("attempts (the time limit of 2 s ran out), "
                             + lines[1].rsplit(", ", 1)[1])
    assert lines[2] == "rb03 (priority 0): no path in 0 attempts (the time limit of 2 s ran " \
                       "out), 0 ms"
    assert lines[3].startswith("plan: scenario=") and " found=1 " in lines[3]
