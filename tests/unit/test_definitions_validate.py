"""``rune validate``: through rune_master.cli.main and through the installed executable."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rune_master.cli import main
from rune_master.definitions.validate import looks_like_rune, run_validate

REPO = Path(__file__).resolve().parents[2]
RUNE_EXE = Path(sys.executable).parent / "rune"

GOOD_RUNE = """BGNSPACELIST
SPACE(map_manager, local, map_manager.so.1)
SPACE(rb01, local, robot.so.1)
ENDSPACELIST
BGNCONDUITLIST
CONDUIT(rb01, map_manager)
ENDCONDUITLIST
"""
GOOD_YAML = """environment: {preset: indoor}
robots:
  - {id: rb01, priority: 1, source: [0, 0], destination: [5, 5]}
"""


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    paths = {
        "good.rune": GOOD_RUNE,
        "bad.rune": GOOD_RUNE.replace("CONDUIT(rb01, map_manager)", "CONDUIT(rb02, map_manager)"),
        "good.yaml": GOOD_YAML,
        "bad.yml": GOOD_YAML.replace("priority: 1", "priority: high"),
        "definition.txt": "# no suffix, but RUNE by content\n" + GOOD_RUNE,
    }
    out = {}
    for name, text in paths.items():
        out[name] = tmp_path / name
        out[name].write_text(text)
    return out


def test_valid_files_exit_zero(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate", str(files["good.rune"]), str(files["good.yaml"]),
                 str(files["definition.txt"])]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [f"{files['good.rune']}: ok (2 spaces, 1 conduit)",
                   f"{files['good.yaml']}: ok (1 robot, 0 obstacles)",
                   f"{files['definition.txt']}: ok (2 spaces, 1 conduit)"]


def test_problems_print_one_line_each_and_exit_one(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["validate", str(files["good.rune"]), str(files["bad.rune"]),
                 str(files["bad.yml"])]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert lines[1] == f"{files['bad.rune']}:6:9: unknown space 'rb02': no SPACE defines it; " \
                       "did you mean 'rb01'?"
    assert lines[2].startswith(f"{files['bad.yml']}:3:26: robots[0].priority: Input should be "
                               "a valid integer")
    assert len(lines) == 3


def test_scenario_directory_is_cross_checked(tmp_path: Path) -> None:
    (tmp_path / "scenario.yaml").write_text(GOOD_YAML.replace("rb01", "rb07"))
    (tmp_path / "experiment.rune").write_text(GOOD_RUNE)
    lines: list[str] = []

    class Out:
        def write(self, text: str) -> None:
            lines.extend(t for t in text.splitlines() if t)

    assert run_validate([str(tmp_path)], out=Out()) == 1  # type: ignore[arg-type]
    assert lines == [
        f"{tmp_path}/scenario.yaml:3:10: robot 'rb07' has no SPACE in {tmp_path}/experiment.rune",
        f"{tmp_path}/experiment.rune:3:7: robot space 'rb01' is not a robot of "
        f"{tmp_path}/scenario.yaml",
    ]


def test_content_sniffing(files: dict[str, Path]) -> None:
    assert looks_like_rune(files["definition.txt"]) and looks_like_rune(files["bad.rune"])
    assert not looks_like_rune(files["good.yaml"])


def test_installed_rune_executable(files: dict[str, Path]) -> None:
    assert RUNE_EXE.exists(), RUNE_EXE
    ok = subprocess.run([str(RUNE_EXE), "validate", str(files["good.rune"]),
                         str(REPO / "scenarios" / "scenario3")],
                        capture_output=True, text=True, timeout=60, check=False)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "scenario3: ok (experiment: 10 robots, 11 spaces)" in ok.stdout
    bad = subprocess.run([str(RUNE_EXE), "validate", str(files["bad.rune"]), "/no/such.rune"],
                         capture_output=True, text=True, timeout=60, check=False)
    assert bad.returncode == 1
    assert bad.stdout.splitlines()[0].startswith(f"{files['bad.rune']}:6:9: unknown space")
    assert bad.stdout.splitlines()[1].startswith("/no/such.rune:1:1: cannot read RUNE file")
