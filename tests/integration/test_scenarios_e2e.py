"""The thesis' scenarios 1 and 2, and the office, end to end as ``rune run`` runs them, checked
on summary.json.

Real containers, the real master, shaper and spaces, in fast mode (the step clock does not wait
for wall time, so a 115 s crossing takes seconds). What the thesis reports for these two runs
(section 6.2.1) is what is asserted: scenario 1's robot sees the obstacle with its 10 m visual
sensor near (−8, 8) and goes round it; scenario 2's robots sense each other and the lower
priority rb01 re-plans; every robot arrives and nothing collides. The office (walls, desks, a
concave counter and a pillar as boxes and polygons) is crossed by ten robots through its
doorways, two of them through the narrow one in opposite directions, without touching a wall.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import pstats
from pathlib import Path

import pytest

from rune_master.run_command import run_scenario

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow]

VISUAL_RANGE_M = 10.0  # Table 6.3; the scenarios' sensors.visual_range
THESIS_SIGHTING = (-8.0, 8.0)  # section 6.2.1: "after detecting it about the coordinate (-8, 8)"
NEAR_M = 1.5


def _run(repo_root: Path, tmp_path: Path, monkeypatch, scenario: str,
         profile: list[str] | None = None, seed: int | None = None) -> dict:
    """One fast run of a shipped scenario, as `rune run S --mode fast [--seed N]` does it."""
    monkeypatch.chdir(repo_root)  # compose/generated and the scenario paths are repo-relative
    code = asyncio.run(run_scenario(Path("scenarios") / scenario, "fast", None, tmp_path,
                                    port=0, profile=profile, seed=seed))
    (folder,) = tmp_path.glob(f"{scenario}-*")
    summary = json.loads((folder / "summary.json").read_text())
    assert code == 0, summary["why"]
    assert {"trajectories.png", "time_to_goal.png", "waiting_turns.png"} <= {
        p.name for p in folder.glob("*.png")}
    summary["folder"] = str(folder)
    return summary


def _every_robot_arrived_unharmed(summary: dict) -> None:
    assert summary["mode"] == "fast" and summary["steps"] > 0
    assert summary["collisions"] == 0
    for r in summary["robots"]:
        assert r["arrived"], f"{r['id']} did not arrive"
        assert r["time_to_goal_s"] >= r["ideal_s"] - summary["step_s"]


def test_scenario1_sees_the_obstacle_where_the_thesis_did(repo_root, tmp_path, monkeypatch,
                                                          docker_client, robot_image,
                                                          root_user) -> None:
    s = _run(repo_root, tmp_path, monkeypatch, "scenario1")
    _every_robot_arrived_unharmed(s)
    (seen,) = s["detections"]
    assert (seen["robot"], seen["obstacle"]) == ("rb01", "obs01")
    assert seen["gap"] <= VISUAL_RANGE_M
    assert math.dist(seen["position"], THESIS_SIGHTING) <= NEAR_M
    (rb01,) = s["robots"]
    assert rb01["replans"] >= 1 and rb01["path_m"] > rb01["straight_m"]


def test_scenario2_lower_priority_robot_gives_way(repo_root, tmp_path, monkeypatch,
                                                  docker_client, robot_image,
                                                  root_user) -> None:
    s = _run(repo_root, tmp_path, monkeypatch, "scenario2", profile=["rb01"])
    _every_robot_arrived_unharmed(s)
    robots = {r["id"]: r for r in s["robots"]}
    assert robots["rb01"]["priority"] < robots["rb02"]["priority"]
    assert robots["rb01"]["replans"] >= 1
    assert {d["robot"] for d in s["neighbour_detections"]} == {"rb01", "rb02"}
    assert (Path(s["folder"]) / "link_rb01_rb02.png").exists()
    # what the containers used while it stepped (their cgroups), and where a robot's step CPU
    # went (its step lines): both real, both there
    usage = s["usage"]
    assert usage["robots"] == 2 and usage["steps"] == s["steps"]
    assert 0 < usage["robot_cpu_ms_per_step"] < 250 and 10 < usage["mem_mib_per_robot"] < 256
    assert usage["others"]["map_manager"]["cpu_s"] > 0
    parts = s["profile"]["robot_cpu_parts"]["mean_ms"]
    assert set(parts) == {"barrier", "frame", "hardware", "application", "update", "send",
                          "report", "log"} and parts["update"] > 0
    # rb01 ran its step loop under cProfile, and its statistics came out with its log
    (prof,) = Path(s["folder"]).glob("logs/*/rb01/rb01.prof")
    assert not list(Path(s["folder"]).glob("logs/*/rb02/*.prof"))
    stats = pstats.Stats(str(prof)).stats  # type: ignore[attr-defined]
    steps = [v for (file, _, name), v in stats.items()
             if file.endswith("robot/space.py") and name == "step"]
    assert steps and steps[0][1] >= s["steps"] - 2  # called once a step (barrier 0 is not)


def _crossings(steps: list[dict], y: float) -> list[tuple[float, float]]:
    """(x where it crossed, +1 northward / -1 southward) for each time a path crosses y."""
    pts = [e["position"] for e in steps]
    out = []
    for (x0, y0), (x1, y1) in itertools.pairwise(pts):
        if (y0 - y) * (y1 - y) < 0:
            f = (y - y0) / (y1 - y0)
            out.append((x0 + f * (x1 - x0), 1.0 if y1 > y0 else -1.0))
    return out


# The office in fast mode, as a new user runs it. Its robots' messages are delayed in wall time
# (5-70 ms here) while a fast step takes 15-35 ms, so which step hears a plan varies from run to
# run, and so does the outcome: before the fix of its deadlock, 1 of 2 runs here ended at the
# time limit with rb04 and rb10 waiting for each other. Two seeds give it two chances; the
# deadlock itself is reproduced deterministically in tests/unit/test_spaces_waiting.py.
@pytest.mark.parametrize("seed", [None, 1], ids=["scenario-seed", "seed-1"])
def test_office_every_robot_crosses_through_the_doorways_without_touching_a_wall(
        repo_root, tmp_path, monkeypatch, docker_client, robot_image, root_user, seed) -> None:
    from rune_master.results.files import load_run

    s = _run(repo_root, tmp_path, monkeypatch, "office", seed=seed)
    _every_robot_arrived_unharmed(s)
    assert (Path(s["folder"]) / "summary.json").exists()
    assert (Path(s["folder"]) / "trajectories.png").stat().st_size > 10_000
    walls = {d["obstacle"] for d in s["detections"] if d["obstacle"].startswith("wall")}
    assert walls and all(d["gap"] <= VISUAL_RANGE_M for d in s["detections"])
    files = load_run(Path(s["folder"]))
    steps = {rid: [e for e in log if e.get("event") == "step"] for rid, log in files.robots.items()}
    # rb02 leaves N2 and rb03 enters it through the narrow doorway (x 13.8-16.2 at y = 16).
    out = [c for c in _crossings(steps["rb02"], 16.0) if c[1] < 0]
    into = [c for c in _crossings(steps["rb03"], 16.0) if c[1] > 0]
    assert out and into
    assert all(13.8 + 1.0 - 0.05 <= x <= 16.2 - 1.0 + 0.05 for x, _ in out + into)  # 0.2 m slack
