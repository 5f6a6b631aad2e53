"""``rune check-space``'s reading of a results folder (``findings``), on folders written here as a
run writes them; the check's real runs are in tests/integration/test_check_space.py."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rune_master.check_space import experiment_folder, findings, image_problem
from rune_master.definitions import load_experiment


def _folder(tmp_path: Path, *, failed: dict | None = None, events: list[dict] = (),
            mm: list[dict] = (), own: list[dict] = (), arrived=("rb01", "rb02"),
            state: str = "stopped") -> Path:
    logs = tmp_path / "logs" / "e1"
    for name, lines in (("map_manager", mm), ("rb02", own)):
        (logs / name).mkdir(parents=True)
        (logs / name / f"{name}.jsonl").write_text("".join(json.dumps(e) + "\n" for e in lines))
    (logs / "master.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    run = {"state": state, "why": "every robot arrived"}
    if failed:
        run["spaces_failed"] = failed
    (tmp_path / "run.json").write_text(json.dumps(run))
    (tmp_path / "summary.json").write_text(json.dumps({"steps": 460, "robots": [
        {"id": r, "arrived": r in arrived, "time_to_goal_s": 113.25, "ideal_s": 113.137}
        for r in ("rb01", "rb02")]}))
    return tmp_path


def test_a_clean_run_passes_with_the_times_to_goal(tmp_path) -> None:
    verdict = findings(_folder(tmp_path))
    assert verdict.passed and verdict.passed_line == (
        "rb02 arrived in 113.25 s (ideal 113.137 s), rb01 in 113.25 s; 0 collisions, 460 steps")


def test_a_reason_that_names_its_step_is_a_finding_at_that_step(tmp_path) -> None:
    why = "step 3: sent 'x': undecodable; expected a report (Table 5.2)"
    verdict = findings(_folder(tmp_path, failed={"rb02": why}, events=[
        {"event": "space_failed", "space": "rb02", "why": why, "step": 4},
        {"event": "space_failed", "space": "rb01", "why": "missed barrier 9", "step": 9}]))
    assert [f.line() for f in verdict.findings] == [
        "step 3: malformed: sent 'x': undecodable; expected a report (Table 5.2)"]


def test_a_silent_robot_is_late_and_never_said_hello_and_a_crash_and_collision_count(
        tmp_path) -> None:
    why = "missed barrier 0 (timeout 33 s)"
    verdict = findings(_folder(
        tmp_path, failed={"rb02": why}, arrived=("rb02",),
        events=[{"event": "space_failed", "space": "rb02", "why": why, "step": 0}],
        mm=[{"event": "initialised", "robots": ["rb01"], "missing": ["rb02"]},
            {"event": "collision", "step": 7, "a": "rb01", "b": "rb02", "distance": 1.2}],
        own=[{"event": "crashed", "where": "step 5", "error": "KeyError: 'x'"}]))
    assert [f.line() for f in verdict.findings] == [
        "step 0: late: missed barrier 0 (timeout 33 s)",
        "step 0: never reported: it never said hello to the Map Manager (TCP 7100 on the "
        "management network, docs/spaces.md)",
        "step 5: crashed: KeyError: 'x' (in step 5)",
        "step 7: collided: with rb01 at distance 1.2 m",
        "end: reference did not arrive: rb01, the project's robot, did not reach its "
        "destination"]


def test_a_refused_robot_is_the_wrong_version_alone(tmp_path) -> None:
    why = "speaks space protocol 2; the master speaks 1 (header Rune-Protocol)"
    verdict = findings(_folder(
        tmp_path, failed={"rb02": why}, arrived=("rb01",),
        events=[{"event": "space_failed", "space": "rb02", "why": why, "step": 0}],
        mm=[{"event": "initialised", "robots": ["rb01"], "missing": ["rb02"]}]))
    assert [f.line() for f in verdict.findings] == [f"step 0: wrong version: {why}"]


def test_a_failed_run_and_a_robot_that_never_arrives(tmp_path) -> None:
    verdict = findings(_folder(tmp_path, arrived=("rb01",), state="failed"))
    assert [f.kind for f in verdict.findings] == ["did not arrive", "run failed"]


def test_the_checks_experiment_is_valid_and_names_the_image(tmp_path) -> None:
    folder = experiment_folder("lab/my-robot:2.0", tmp_path / "check")
    experiment = load_experiment(folder / "scenario.yaml", folder / "experiment.rune")
    rb02 = experiment.definition.space("rb02")
    assert (rb02.kind, rb02.image) == ("robot", "lab/my-robot:2.0")
    assert experiment.definition.space("rb01").image == "robot"


@pytest.mark.parametrize("image", ["My/Robot", "robot image", ""])
def test_an_image_name_a_module_cannot_have_is_refused(image) -> None:
    assert "bad image name" in (image_problem(image) or "")
    assert image_problem("lab/robot:1.0") is None
