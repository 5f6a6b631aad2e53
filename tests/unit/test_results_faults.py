"""The faults of a run in its results: ``summary.json``'s ``faults``, the plots, the CLI line.

A synthetic results folder (as :mod:`test_results_summary` builds it) gets a ``faults.jsonl``
written the way the fault injector journals: a kill, a pause and a partition that heal, a fault
skipped, and lines that are not transitions. The figures are checked by what was drawn on their
axes (the fault artists carry the gid ``fault:<id>``), caught as each figure is saved.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from test_results_plots import _add_link
from test_results_summary import STEP_S, polyline_plan, write_folder

from rune_master.results import load_run, summarize, write_results
from rune_master.results import plots as plots_module
from rune_master.results.__main__ import main

EMPTY = {"injected": 0, "applied": 0, "healed": 0, "skipped": 0, "failed": 0, "by_kind": {},
         "intervals": [], "list": [], "unreadable_lines": 0}


def line(fault: str, outcome: str, step: int, kind: str, targets: list[str], *,
         applied_step: int | None = None, why: str | None = None, **extra) -> dict:
    """A journal line as the injector writes it (``t`` = step × step_s)."""
    return {"fault": fault, "outcome": outcome, "step": step, "t": step * STEP_S,
            "wall": 1000.0 + step, "kind": kind, "description": f"{kind} {','.join(targets)}",
            "planned_step": applied_step if applied_step is not None else step,
            "for_s": extra.pop("for_s", None), "targets": targets,
            "groups": extra.pop("groups", None), "link": None, "applied_step": applied_step,
            "applied_wall": None if applied_step is None else 1000.0 + applied_step,
            "healed_step": step if outcome == "healed" else None, "why": why,
            "where": extra.pop("where", "scenario.yaml:40:5")}


SIDES = [["rb01"], ["rb02"]]
JOURNAL = [
    line("2", "applied", 2, "pause", ["rb01"], applied_step=2, for_s=1.0),
    line("1", "applied", 4, "kill", ["rb02"], applied_step=4),
    line("2", "healed", 6, "pause", ["rb01"], applied_step=2, for_s=1.0),
    line("3", "applied", 8, "partition", [], applied_step=8, for_s=1.0, groups=SIDES),
    line("api1", "skipped", 9, "kill", ["rb02"], why="rb02 is out of the run (killed)",
         where="api"),
    line("3", "healed", 12, "partition", [], applied_step=8, for_s=1.0, groups=SIDES),
]
BAD = ['{"fault": "9", "outcome": "applied", "st', "not json at all",
       json.dumps({"fault": "7", "outcome": "exploded", "step": 3, "t": 0.75}),
       json.dumps(["a", "list"])]


def write_journal(folder: Path, lines: list[dict], bad: list[str] = ()) -> None:
    """``bad[0]`` is the torn last line (a crash mid-write); the others fall among the good."""
    text = [json.dumps(e) for e in lines]
    for i, b in enumerate(bad[1:]):
        text.insert(min(2 * i + 1, len(text)), b)
    text += ["", *bad[:1]]  # a blank line is no transition, and not counted as unreadable
    (folder / "faults.jsonl").write_text("\n".join(text))


def faulty_folder(folder: Path) -> dict:
    plans = {"rb01": polyline_plan((0.0, 0.0), [0, 90], [3.0, 3.0]),
             "rb02": polyline_plan((6.0, 0.0), [180], [5.0], waits={0: 1.0})}
    facts = write_folder(folder, plans)
    _add_link(folder, np.linspace(0.0, 1.0, facts["steps"]).tolist())
    write_journal(folder, JOURNAL, BAD)
    return facts


# -- summary.json ---------------------------------------------------------------------------
def test_the_summary_counts_the_faults_and_their_intervals(tmp_path: Path) -> None:
    faulty_folder(tmp_path)
    f = summarize(load_run(tmp_path))["faults"]
    assert {k: f[k] for k in ("injected", "applied", "healed", "skipped", "failed")} == \
        {"injected": 4, "applied": 3, "healed": 2, "skipped": 1, "failed": 0}
    assert f["unreadable_lines"] == len(BAD)
    zero = {"applied": 0, "healed": 0, "skipped": 0, "failed": 0}
    assert f["by_kind"] == {"kill": {**zero, "applied": 1, "skipped": 1},
                            "pause": {**zero, "applied": 1, "healed": 1},
                            "partition": {**zero, "applied": 1, "healed": 1}}
    assert list(f["by_kind"]) == ["kill", "pause", "partition"]
    spans = [(i["fault"], i["kind"], i["targets"], i["from_step"], i["to_step"], i["from_t"],
              i["to_t"]) for i in f["intervals"]]
    assert spans == [("2", "pause", ["rb01"], 2, 6, 0.5, 1.5),
                     ("1", "kill", ["rb02"], 4, None, 1.0, None),
                     ("3", "partition", [], 8, 12, 2.0, 3.0)]
    assert f["intervals"][0]["description"] == "pause rb01"
    last = {e["fault"]: (e["outcome"], e["why"]) for e in f["list"]}
    assert last == {"2": ("healed", None), "1": ("applied", None), "3": ("healed", None),
                    "api1": ("skipped", "rb02 is out of the run (killed)")}
    assert [e["fault"] for e in f["list"]] == ["2", "1", "3", "api1"]  # as first journalled
    assert next(e for e in f["list"] if e["fault"] == "api1")["where"] == "api"


def test_a_fault_in_force_at_the_end_and_one_whose_applied_line_was_lost(tmp_path: Path) -> None:
    faulty_folder(tmp_path)
    ended = "the run ended: every robot arrived"
    write_journal(tmp_path, [
        line("4", "applied", 3, "isolate", ["rb02"], applied_step=3, for_s=60.0),
        line("4", "healed", 20, "isolate", ["rb02"], applied_step=3, why=ended),
        line("5", "healed", 9, "link", ["rb01", "rb02"], applied_step=5),  # its applied: torn
        line("6", "applied", 10, "pause", ["rb01"], applied_step=10),
        line("6", "failed", 14, "pause", ["rb01"], applied_step=10, why="thaw: gone"),
    ])
    f = summarize(load_run(tmp_path))["faults"]
    assert (f["injected"], f["applied"], f["healed"], f["failed"]) == (3, 3, 2, 1)
    assert [(i["fault"], i["from_step"], i["to_step"], i["to_t"]) for i in f["intervals"]] == \
        [("4", 3, 20, 5.0), ("5", 5, 9, 2.25), ("6", 10, None, None)]
    assert {e["fault"]: e["why"] for e in f["list"]}["4"] == ended


def test_without_a_journal_the_faults_are_empty_and_nothing_else_changes(tmp_path: Path) -> None:
    faulty_folder(tmp_path)
    (tmp_path / "faults.jsonl").unlink()
    plain = write_results(tmp_path)
    assert plain["faults"] == EMPTY
    assert "progress.png" not in plain["plots"]
    (tmp_path / "faults.jsonl").write_text("")  # an empty journal: no faults either
    assert write_results(tmp_path) == plain
    write_journal(tmp_path, JOURNAL, BAD)
    faulty = write_results(tmp_path)
    assert faulty["faults"] != EMPTY
    assert {k: v for k, v in faulty.items() if k not in ("faults", "plots")} == \
        {k: v for k, v in plain.items() if k not in ("faults", "plots")}
    assert faulty["plots"] == [*plain["plots"], "progress.png"]


def test_the_command_prints_one_faults_line(tmp_path: Path, capsys) -> None:
    faulty_folder(tmp_path)
    assert main([str(tmp_path), "--no-plots"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1] == (f"{tmp_path}: faults: 4 injected, 3 applied, 2 healed, 1 skipped, "
                      f"0 failed ({len(BAD)} unreadable lines in faults.jsonl)")
    (tmp_path / "faults.jsonl").unlink()
    assert main([str(tmp_path), "--no-plots"]) == 0
    assert "faults:" not in capsys.readouterr().out


# -- the plots ------------------------------------------------------------------------------
@pytest.fixture
def figures(monkeypatch) -> dict:
    """Every figure the plots save, by file name (still inspectable once closed)."""
    saved: dict = {}
    real = plots_module.save_figure

    def keep(fig, path: Path) -> Path:
        saved[Path(path).name] = fig
        return real(fig, path)

    monkeypatch.setattr(plots_module, "save_figure", keep)
    return saved


def _fault_artists(ax, fid: str) -> list:
    return [a for a in [*ax.patches, *ax.lines] if a.get_gid() == f"fault:{fid}"]


def _x_extent(patch: Patch) -> tuple[float, float]:
    xs = patch.get_patch_transform().transform(patch.get_path().vertices)[:, 0]
    return float(xs.min()), float(xs.max())


def test_the_time_plots_shade_the_fault_intervals_and_mark_the_kill(tmp_path: Path,
                                                                     figures: dict) -> None:
    facts = faulty_folder(tmp_path)
    summary = write_results(tmp_path)
    assert {"link_rb01_rb02.png", "progress.png"} <= set(summary["plots"])
    for name in ("link_rb01_rb02.png", "progress.png"):
        assert (tmp_path / name).read_bytes().startswith(b"\x89PNG")
        axes = figures[name].axes
        assert len(axes) >= 2
        for ax in axes:
            (pause,) = _fault_artists(ax, "2")
            (partition,) = _fault_artists(ax, "3")
            assert isinstance(pause, Patch) and _x_extent(pause) == pytest.approx((0.5, 1.5))
            assert isinstance(partition, Patch)
            assert _x_extent(partition) == pytest.approx((2.0, 3.0))
            assert 0 < pause.get_alpha() < 0.5  # light, translucent
            assert pause.get_facecolor()[:3] != partition.get_facecolor()[:3]
            (kill,) = _fault_artists(ax, "1")
            assert isinstance(kill, Line2D) and list(kill.get_xdata()) == [1.0, 1.0]
            assert _fault_artists(ax, "api1") == []  # skipped: never in force
        legends = [ax.get_legend() for ax in axes if ax.get_legend()]
        labels = {t.get_text() for lg in legends for t in lg.get_texts()}
        assert {"fault: kill", "fault: pause", "fault: partition"} <= labels
        assert sum(t.startswith("fault: ") for t in labels) == 3  # one entry per kind
    assert facts["steps"] > 12


def test_a_fault_never_healed_is_shaded_to_the_end_of_the_plot(tmp_path: Path,
                                                                figures: dict) -> None:
    facts = faulty_folder(tmp_path)
    write_journal(tmp_path, [line("4", "applied", 3, "isolate", ["rb02"], applied_step=3)])
    write_results(tmp_path)
    last_t = (facts["steps"] - 1) * STEP_S
    for ax in figures["link_rb01_rb02.png"].axes:
        (span,) = _fault_artists(ax, "4")
        assert _x_extent(span) == pytest.approx((0.75, last_t))


def test_the_trajectories_mark_where_the_killed_robot_stopped(tmp_path: Path,
                                                              figures: dict) -> None:
    faulty_folder(tmp_path)
    write_results(tmp_path)
    (ax,) = figures["trajectories.png"].axes
    log = load_run(tmp_path).robots["rb02"]
    at_kill = next(e["position"] for e in log if e.get("event") == "step" and e["step"] == 4)
    (x,) = [a for a in ax.lines if a.get_gid() == "killed:rb02"]
    assert x.get_marker() == "X"
    assert [float(x.get_xdata()[0]), float(x.get_ydata()[0])] == pytest.approx(at_kill)
    assert not any(a.get_gid() == "killed:rb01" for a in ax.lines)  # paused, not killed
    assert any(t.get_text() == "rb02" and tuple(t.xy) == pytest.approx(at_kill)
               for t in ax.texts)
    assert "killed (fault)" in {t.get_text() for t in ax.get_legend().get_texts()}
