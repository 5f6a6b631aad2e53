"""Hostile and careless inputs to the two definition files: each is answered with a clear
``FILE:LINE:COL`` problem within a bound of time, never a hang, a crash or a flood of lines.

The bound (:data:`BOUND_S`) is wall time on a busy 2-core CI machine; every case here takes a
few milliseconds to a few hundred today, so a failure means the work grew with the input again.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from rune_text import rune_definition

from rune_master.definitions import (
    DefinitionError,
    load_definition,
    load_scenario_file,
    parse_definition,
    parse_scenario,
)
from rune_master.definitions.errors import MAX_PROBLEMS
from rune_master.definitions.files import MAX_INPUT_BYTES

BOUND_S = 2.0
MINIMAL = "environment: {preset: outdoor}\nrobots:\n  - {id: rb01, priority: 1, source: [0, 0], " \
          "destination: [5, 0]}\n"


def problems_within(call: Callable[[], object], bound_s: float = BOUND_S) -> list[str]:
    """The problems ``call`` raises, checked to come within ``bound_s``."""
    t0 = time.monotonic()
    with pytest.raises(DefinitionError) as caught:
        call()
    took = time.monotonic() - t0
    assert took < bound_s, f"took {took:.2f} s (bound {bound_s} s)"
    return [str(p) for p in caught.value.problems]


def laughs(levels: int, width: int = 9) -> str:
    """The "billion laughs": each anchor a list of ``width`` aliases of the one before."""
    lines = [f"a0: &a0 [{', '.join(['lol'] * width)}]"]
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * width)}]")
    return "\n".join(lines) + "\n"


def test_an_alias_bomb_is_refused_where_it_grows_too_large() -> None:
    found = problems_within(lambda: parse_scenario(laughs(9), "s.yaml"))
    assert found == ["s.yaml:6:5: YAML: aliases expand this to more than 200,000 values"]


@pytest.mark.parametrize("text, where", [
    ("environment: &e {x: *e}\n", "s.yaml:1:14"),
    ("robots: &r [*r]\nenvironment: {preset: indoor}\n", "s.yaml:1:9"),
    ("a: &a\n  b:\n    - c: *a\n", "s.yaml:1:4"),
])
def test_a_recursive_alias_is_refused_at_its_anchor(text: str, where: str) -> None:
    assert problems_within(lambda: parse_scenario(text, "s.yaml")) == [
        f"{where}: YAML: recursive alias: this anchored value contains an alias of itself"]


def test_aliases_that_stay_small_are_still_read() -> None:
    text = MINIMAL.replace("robots:", "defaults: &d {radius: 0.5}\nrobots:") \
        .replace("{id: rb01,", "{<<: *d, id: rb01,")
    with pytest.raises(DefinitionError, match=r"defaults: unknown field"):
        parse_scenario(text, "s.yaml")  # read, aliases and all; the schema decides the rest


def test_deep_nesting_and_a_text_over_the_limit_are_refused_at_once() -> None:
    assert problems_within(lambda: parse_scenario("[" * 200_000, "s.yaml")) == [
        "s.yaml:1:65: YAML: nested deeper than 64 levels"]
    big = "description: '" + "x" * MAX_INPUT_BYTES + "'\n"
    (only,) = problems_within(lambda: parse_scenario(big, "s.yaml"))
    assert only.startswith("s.yaml:1:1: the text is 262,160 bytes; at most 262,144 are read")


def test_a_thousand_listed_robots_parse_quickly_and_more_are_refused() -> None:
    def listing(n: int) -> str:
        return "environment: {preset: outdoor}\nrobots:\n" + "".join(
            f"  - {{id: r{i}, priority: {i}, source: [{i % 32 * 3}, {i // 32 * 3}], "
            f"destination: [{i % 32 * 3}, {i // 32 * 3 + 200}]}}\n" for i in range(n))

    t0 = time.monotonic()
    assert len(parse_scenario(listing(1024), "s.yaml").robots) == 1024
    assert time.monotonic() - t0 < BOUND_S
    found = problems_within(lambda: parse_scenario(listing(1025), "s.yaml"))
    assert found == ["s.yaml:3:3: robots: List should have at most 1024 items after "
                     "validation, not 1025"]


def test_overlapping_robots_report_at_most_the_cap_and_count_the_rest() -> None:
    text = "environment: {preset: outdoor}\nrobots:\n" + "".join(
        f"  - {{id: r{i}, priority: {i}, source: [0, 0], destination: [{i}, 50]}}\n"
        for i in range(300))
    found = problems_within(lambda: parse_scenario(text, "s.yaml"))
    assert len(found) == MAX_PROBLEMS + 1
    overlaps = 300 * 299 // 2  # every pair starts overlapping
    assert found[-1].endswith(f"… and {overlaps - MAX_PROBLEMS:,} more problems"), found[-1]


@pytest.mark.parametrize("name", ["../../x", "/abs/path", "x" * 300, "two\nlines", ".hidden",
                                  "a/b", ""])
def test_a_name_that_is_no_single_folder_name_is_refused(name: str) -> None:
    text = f"name: {name!r}\n" + MINIMAL if "\n" not in name else \
        'name: "two\\nlines"\n' + MINIMAL
    (only,) = problems_within(lambda: parse_scenario(text, "s.yaml"))
    assert only.startswith("s.yaml:1:7: name: String should match pattern"), only


def test_a_scenario_without_a_name_is_named_after_its_folder_as_a_folder_can_be(
        tmp_path: Path) -> None:
    folder = tmp_path / "my scenario (v2)"
    folder.mkdir()
    (folder / "scenario.yaml").write_text(MINIMAL)
    assert load_scenario_file(folder / "scenario.yaml").scenario.name == "my_scenario__v2_"
    assert parse_scenario(MINIMAL, "<scenario_text>").name == "scenario"


def test_paths_that_are_no_regular_file_are_refused_without_reading(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)  # no writer: a plain open would block forever
    large = tmp_path / "large.yaml"
    large.write_bytes(b"#" * (MAX_INPUT_BYTES + 1))
    binary = tmp_path / "binary.rune"
    binary.write_bytes(b"\xff\xfe\x00rune")
    cases = {
        str(fifo): "cannot read scenario file: not a regular file",
        "/dev/zero": "cannot read scenario file: not a regular file",
        "/dev/urandom": "cannot read scenario file: not a regular file",
        str(tmp_path): "cannot read scenario file: it is a directory",
        str(large): "cannot read scenario file: it is 262,145 bytes; at most 262,144 are read",
        "x\0y.yaml": "cannot read scenario file: the path contains a NUL byte",
        str(tmp_path / "none.yaml"): "cannot read scenario file: No such file or directory",
    }
    for path, message in cases.items():
        (only,) = problems_within(lambda p=path: load_scenario_file(p))
        assert only.startswith(f"{path}:1:1: {message}"), only
    (only,) = problems_within(lambda: load_definition(binary))
    assert only == f"{binary}:1:1: cannot read RUNE file: not UTF-8 text (byte 0)"


def test_a_thousand_space_lines_over_one_range_give_one_problem_each_not_a_million() -> None:
    text = ("BGNSPACELIST\n" + "SPACE(rb[1-1023], local, robot.so.1)\n" * 1000
            + "ENDSPACELIST\nBGNCONDUITLIST\nCONDUIT(rb*, rb*)\nENDCONDUITLIST\n")
    found = problems_within(lambda: parse_definition(text, "x.rune"))
    assert found[0] == ("x.rune:3:7: duplicate spaces 'rb1' … 'rb1023' (1023 names; first "
                        "defined at x.rune:2:7)")
    assert found[-1] == "x.rune:6:1: the SPACE statements name more than 4,096 spaces, " \
                        "repeats counted"
    assert len(found) == 4


def test_ten_full_meshes_over_1024_spaces_are_one_matrix() -> None:
    text = over_1024_spaces("CONDUIT(*, *)\n" * 10)
    t0 = time.monotonic()
    d = parse_definition(text, "x.rune")
    assert time.monotonic() - t0 < BOUND_S
    assert len(d.conduits) == 1024 * 1023
    assert d.connected("rb0001", "mm") and not d.connected("mm", "mm")
    assert len(d.peers("rb0500")) == 1023


def over_1024_spaces(conduits: str) -> str:
    """1,023 robots and a Map Manager, with these CONDUIT lines."""
    return ("BGNSPACELIST\nSPACE(rb[0001-1023], local, robot.so.1)\n"
            "SPACE(mm, local, map_manager.so.1)\nENDSPACELIST\nBGNCONDUITLIST\n" + conduits
            + "ENDCONDUITLIST\n")


def test_many_distinct_patterns_are_capped() -> None:
    text = over_1024_spaces("".join(f"CONDUIT(rb*{i}, mm)\n" for i in range(5000)))
    found = problems_within(lambda: parse_definition(text, "x.rune"))
    assert "x.rune:262:9: more than 256 different CONDUIT patterns; each is matched against " \
        "every space" in found, found[:3]


def test_unknown_names_by_the_thousand_are_answered_quickly() -> None:
    text = over_1024_spaces("".join(f"CONDUIT(nobody{i}, mm)\n" for i in range(3000)))
    found = problems_within(lambda: parse_definition(text, "x.rune"))
    assert len(found) == MAX_PROBLEMS + 1
    assert found[0] == "x.rune:6:9: unknown space 'nobody0': no SPACE defines it"


def test_a_planning_budget_beyond_a_step_is_refused() -> None:
    text = MINIMAL + "planner: {t: 1e9}\n"
    assert problems_within(lambda: parse_scenario(text, "s.yaml")) == [
        "s.yaml:4:14: planner.t: Input should be less than or equal to 5"]


def rune_cli(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rune_master.cli", *args], capture_output=True,
                          text=True, timeout=60, **kwargs)


def test_rune_validate_answers_hostile_files_fast(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text(laughs(9))
    t0 = time.monotonic()
    out = rune_cli("validate", str(fifo), "/dev/zero", str(bomb))
    assert time.monotonic() - t0 < 10  # an interpreter starting, then three quick answers
    assert out.returncode == 1 and out.stderr == ""
    assert out.stdout.splitlines() == [
        f"{fifo}:1:1: cannot read scenario file: not a regular file",
        "/dev/zero:1:1: cannot read scenario file: not a regular file",
        f"{bomb}:6:5: YAML: aliases expand this to more than 200,000 values"]


def test_rune_validate_into_a_pipe_closed_early_ends_quietly(tmp_path: Path) -> None:
    many = tmp_path / "many.rune"
    many.write_text(rune_definition({"rb[001-100]": "local"}).replace(
        "CONDUIT(", "CONDUIT(nobody, rb001)\nCONDUIT(") * 1)
    files = [str(many)] * 200  # 200 × problems: more than a pipe's buffer
    validate = subprocess.Popen([sys.executable, "-m", "rune_master.cli", "validate", *files],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert validate.stdout is not None and validate.stderr is not None
    validate.stdout.readline()
    validate.stdout.close()  # as `| head -1` does
    err = validate.stderr.read().decode()
    assert validate.wait(30) == 1
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
