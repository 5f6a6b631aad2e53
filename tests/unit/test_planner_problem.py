"""``rune plan``: the JSON problem schema, its errors, and the printed result."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from robot.planner import trajectory_collides
from robot.planner.problem import ProblemError, parse_problem, run_plan_command
from runespace.trajectory import Trajectory

SCENARIO1 = {
    "robot": {"radius": 1.0, "vmax": 0.5, "source": [-20, 20], "destination": [20, -20], "t0": 0},
    "static_obstacles": [{"x": 0, "y": 0, "radius": 1.0}],
    "moving_obstacles": [{"radius": 1.0, "trajectory": [[0, 20, -20], [113, -20, 20]]}],
    "algorithm": 2,
    "params": {"t": 0.2, "max_expansions": 400},
    "seed": 1,
}


def _run(tmp_path: Path, problem: dict, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    path = tmp_path / "problem.json"
    path.write_text(json.dumps(problem))
    code = run_plan_command(str(path))
    out, err = capsys.readouterr()
    return code, out, err


def test_a_problem_file_prints_a_safe_result(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = _run(tmp_path, SCENARIO1, capsys)
    assert code == 0 and err == ""
    result = json.loads(out)
    assert {"found", "trajectory", "arrival_time", "plan_ms"} <= result.keys()
    assert result["found"] is True
    w = np.array(result["trajectory"])
    assert w[0].tolist() == [0, -20, 20] and w[-1, 1:].tolist() == [20, -20]
    assert result["arrival_time"] == w[-1, 0]
    problem, _ = parse_problem(json.dumps(SCENARIO1))
    assert not trajectory_collides(Trajectory(w), problem.static, problem.moving, 1.0)


def test_standard_input_and_defaults(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(
        "sys.stdin", io.StringIO('{"robot": {"source": [0, 0], "destination": [3, 4]}}')
    )
    assert run_plan_command("-") == 0
    result = json.loads(capsys.readouterr().out)
    assert result["trajectory"] == [[0.0, 0.0, 0.0], [10.0, 3.0, 4.0]]  # 5 m at 0.5 m/s


def test_the_same_seed_gives_the_same_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    problem = {**SCENARIO1, "params": {"t": 30, "max_expansions": 120, "patience": 1000}}
    first = json.loads(_run(tmp_path, problem, capsys)[1])
    second = json.loads(_run(tmp_path, problem, capsys)[1])
    assert first["trajectory"] == second["trajectory"]


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"robot": {"vmax": -1, "source": [0, 0], "destination": [1, 1]}}, "robot.vmax"),
        ({"robot": {"vamx": 1, "source": [0, 0], "destination": [1, 1]}}, "robot.vamx"),
        ({"robot": {"source": [0, 0]}}, "robot.destination"),
        ({"params": {"d_min": 9, "D_max": 2}}, "params"),
        ({"params": {"K": 0}}, "params.K"),
        ({"algorithm": 3}, "algorithm"),
        (
            {"moving_obstacles": [{"radius": 1, "trajectory": [[5, 0, 0], [1, 0, 0]]}]},
            "moving_obstacles.0.trajectory",
        ),
        ({"static_obstacles": [{"type": "boxx", "x": 1}]}, "static_obstacles.0"),
        (
            {"static_obstacles": [{"type": "polygon", "points": [[0, 0], [2, 2], [2, 0], [0, 2]]}]},
            "points",
        ),
    ],
)
def test_an_invalid_problem_names_the_field_on_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], change: dict, field: str
) -> None:
    code, out, err = _run(tmp_path, {**SCENARIO1, **change}, capsys)
    assert code == 1 and out == ""
    assert field in err and err.count("\n") == 1 and "Traceback" not in err


def test_not_json_and_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ProblemError, match="line 1"):
        parse_problem('{"robot": ')
    assert run_plan_command(str(tmp_path / "nope.json")) == 1
    assert "cannot read" in capsys.readouterr().err


def test_an_unreachable_destination_is_a_result_not_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocked = {**SCENARIO1, "static_obstacles": [{"x": 20, "y": -20, "radius": 2.0}]}
    code, out, _ = _run(tmp_path, blocked, capsys)
    result = json.loads(out)
    assert code == 0 and result["found"] is False and result["trajectory"] == []
    assert "destination" in result["reason"]


def test_box_and_polygon_obstacles_are_avoided(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    problem = {
        **SCENARIO1,
        "moving_obstacles": [],
        "static_obstacles": [
            {"type": "box", "x": 0, "y": 0, "width": 6, "height": 6, "angle_deg": 45},
            {"type": "polygon", "points": [[-12, 8], [-8, 12], [-12, 12]]},
        ],
    }
    result = json.loads(_run(tmp_path, problem, capsys)[1])
    assert result["found"]
    parsed, _ = parse_problem(json.dumps(problem))
    w = Trajectory(result["trajectory"])
    assert not trajectory_collides(w, parsed.static, parsed.moving, 1.0, shapes=parsed.shapes)
    assert len(w) > 2  # the straight line is blocked by the box
