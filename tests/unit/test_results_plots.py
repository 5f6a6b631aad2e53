"""The figures and the watched pair's ΔQ: drawn from the folder, and recorded by the engine.

The plots are checked as files (real PNGs, one per figure, the link figure only when the run
watched a pair) and by what they were drawn from: the link series read back from the master's
step events must be the ΔQ the engine's link table gave for that pair at that step.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
from test_engine import make_engine, run_all
from test_results_summary import polyline_plan, write_folder

from rune_master.results import write_results
from rune_master.results.plots import link_series

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _add_link(folder: Path, loss: list[float]) -> None:
    """Put a watched pair's ΔQ into the synthetic master log (as the engine publishes it)."""
    master = folder / "logs" / "e0test" / "master.jsonl"
    events = [json.loads(line) for line in master.read_text().splitlines()]
    steps = [e for e in events if e["event"] == "step"]
    for e, p in zip(steps, loss, strict=False):
        e["link"] = {"loss": p, "delay_ms": 2.0 + 10 * p, "jitter_ms": 0.5,
                     "bandwidth_bps": (1 - p) * 5e6, "linked": p < 1.0}
    events.insert(2, {"event": "link_watch", "time": 15.0, "src": "rb01", "dst": "rb02"})
    master.write_text("".join(json.dumps(e) + "\n" for e in events))


def test_every_figure_is_a_png_in_the_folder(tmp_path: Path) -> None:
    plans = {"rb01": polyline_plan((0.0, 0.0), [0, 90], [3.0, 3.0]),
             "rb02": polyline_plan((6.0, 0.0), [180], [5.0], waits={0: 1.0})}
    facts = write_folder(tmp_path, plans)
    loss = np.linspace(0.0, 1.0, facts["steps"]).tolist()
    _add_link(tmp_path, loss)
    summary = write_results(tmp_path)
    names = {"trajectories.png", "time_to_goal.png", "waiting_turns.png", "link_rb01_rb02.png"}
    assert set(summary["plots"]) == names
    for name in names:
        data = (tmp_path / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5000
    pair, series = link_series(
        [json.loads(x) for x in (tmp_path / "logs/e0test/master.jsonl").read_text().split("\n")
         if x])
    assert pair == ("rb01", "rb02")
    assert series["loss"].tolist() == loss
    assert series["linked"].tolist() == [float(p < 1.0) for p in loss]


def test_no_watched_pair_no_link_figure(tmp_path: Path) -> None:
    write_folder(tmp_path, {"rb01": polyline_plan((0.0, 0.0), [0], [3.0])})
    summary = write_results(tmp_path)
    assert not any(p.startswith("link_") for p in summary["plots"])


def test_the_engine_publishes_the_watched_pairs_delta_q_every_step() -> None:
    """Robots part at 2 m a step: the watched pair is linked, its loss grows, then no link."""
    engine, barrier, _, events = make_engine(time_limit_s=3.0)
    asyncio.run(run_all(engine, barrier))
    watch = [e for e in events if e["event"] == "link_watch"]
    assert [(e["src"], e["dst"]) for e in watch] == [("rb01", "rb02")]
    _, series = link_series(events)
    steps = [e for e in events if e["event"] == "step"]
    assert len(series["t"]) == len(steps) > 4
    distance = 5.0 + 2.0 * np.arange(len(steps))  # where the test's Map Manager put rb02
    linked = series["linked"] > 0.5
    assert linked[0] and not linked[-1]
    assert (distance[linked] < distance[~linked].min()).all()  # in range, then out of range
    assert np.all(np.diff(series["loss"][linked]) >= 0)
    assert np.all(series["bandwidth_bps"][~linked] == 0)
