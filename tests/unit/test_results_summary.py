"""summary.json from a synthetic results folder: robots that follow known planned paths.

Each test robot follows a planned :class:`Trajectory` (corners at arbitrary times, waits on the
step grid); the folder is written the way ``rune run`` leaves it — positions sampled every step
as the Map Manager moves the robot, arrival where the sample reaches the destination. The
expectations come from the planned paths themselves (the planner's own metrics on the plan,
straight-line distance over top speed), so the summary must see through the sampling.
"""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rune_master.results import ResultsError, load_run, summarize, write_results
from rune_master.results.__main__ import main
from rune_master.results.summary import restore_corners
from runespace.metrics import turn_count, waiting_time
from runespace.trajectory import Trajectory

STEP_S = 0.25
VMAX = 0.5
ARRIVE_EPS_M = 1e-3


def polyline_plan(start, headings_deg, lengths, waits=None, vmax=VMAX) -> Trajectory:
    """A path at top speed along ``lengths`` metres in ``headings_deg``; ``waits[i]`` seconds
    (whole steps) of standing still before leg ``i``, started on the step grid."""
    t, (x, y) = 0.0, start
    rows = [[t, x, y]]
    for i, (h, d) in enumerate(zip(headings_deg, lengths, strict=True)):
        if waits and waits.get(i):
            t = math.ceil(t / STEP_S - 1e-9) * STEP_S  # reach the next sample, then wait
            if t > rows[-1][0]:
                rows.append([t, x, y])
            t += waits[i]
            rows.append([t, x, y])
        x, y = x + d * math.cos(math.radians(h)), y + d * math.sin(math.radians(h))
        t += d / vmax
        rows.append([t, x, y])
    return Trajectory(rows)


def sampled(plan: Trajectory, extra_steps: int = 3) -> tuple[list[dict], int]:
    """Step lines as the robot logs them, and the step whose end is the arrival."""
    dst = plan.points[-1]
    n = math.ceil(plan.end_time / STEP_S) + 1
    pos = plan.positions_at(np.arange(n + extra_steps) * STEP_S)
    arrive = next(k for k in range(len(pos)) if np.linalg.norm(pos[k] - dst) < ARRIVE_EPS_M)
    lines = [{"event": "step", "time": 1000.0 + k, "step": k, "t": k * STEP_S,
              "position": pos[k].tolist(), "velocity": [0.0, 0.0],
              "state": "arrived" if k >= arrive else "moving", "neighbours": 0}
             for k in range(len(pos))]
    return lines, arrive


def write_folder(folder: Path, plans: dict[str, Trajectory], *, plan_ms: dict | None = None,
                 collisions: int = 0, wall_per_step: float = 0.05, overruns=(),
                 missing: dict | None = None, sightings: list[dict] = ()) -> dict:
    """A results folder as ``rune run`` writes it; returns facts the tests check against."""
    exp = "e0test"
    logs = folder / "logs" / exp
    robots, mm, facts = [], [], {"arrive_t": {}}
    for rid, plan in plans.items():
        src, dst = plan.points[0].tolist(), plan.points[-1].tolist()
        robots.append({"id": rid, "priority": len(robots) + 1, "radius": 1.0, "source": src,
                       "destination": dst, "max_velocity": VMAX})
        lines, arrive = sampled(plan)
        for k, ms in (plan_ms or {}).get(rid, {}).items():
            lines[k].update(plan_ms=ms, found=True)
        log = [{"event": "settings", "time": 999.0, **robots[-1]}, *lines]
        for k in (missing or {}).get(rid, ()):  # a lost frame: the robot logs a stale position
            log.insert(k + 1, {"event": "frame_missing", "time": 1000.0 + k, "step": k})
            lines[k]["position"] = lines[k - 1]["position"]
        (logs / rid).mkdir(parents=True)
        (logs / rid / f"{rid}.jsonl").write_text("".join(json.dumps(e) + "\n" for e in log))
        mm.append({"event": "arrival", "time": 1.0, "step": arrive - 1, "t": arrive * STEP_S,
                   "robot": rid, "position": dst})
        facts["arrive_t"][rid] = arrive * STEP_S
    mm += [{"event": "collision", "time": 2.0, "step": 3, "t": 1.0, "a": "rb01", "b": "obs01",
            "distance": 1.5, "reach": 2.0, "total": i + 1} for i in range(collisions)]
    mm += list(sightings)
    (logs / "map_manager").mkdir(parents=True)
    (logs / "map_manager" / "map_manager.jsonl").write_text(
        "".join(json.dumps(e) + "\n" for e in mm))
    steps = int(max(facts["arrive_t"].values()) / STEP_S) + 1
    master = [{"event": "state", "time": 10.0, "state": "starting", "why": None},
              {"event": "state", "time": 14.5, "state": "running", "why": None}]
    master += [{"event": "step", "time": 20.0 + k * wall_per_step, "step": k, "t": k * STEP_S,
                "overrun": k in overruns, "changed_pairs": 0, "arrived": 0, "live": 2,
                "wall": 20.0 + k * wall_per_step} for k in range(steps)]
    end = 20.0 + steps * wall_per_step
    master += [{"event": "state", "time": end, "state": "stopping", "why": "arrived"},
               *({"event": "progress", "time": end + 30.0 + i, "what": "removing", "done": i,
                  "total": 2} for i in (1, 2))]
    (logs / "master.jsonl").write_text("".join(json.dumps(e) + "\n" for e in master))
    (folder / "run.json").write_text(json.dumps(
        {"experiment": exp, "scenario": "synthetic", "mode": "fast", "algorithm": 2,
         "state": "stopped", "why": "every robot arrived", "teardown_s": 3.25,
         "ended": datetime.fromtimestamp(end + 33.5, UTC).isoformat()}))
    (folder / "scenario.json").write_text(json.dumps(
        {"name": "synthetic", "robots": robots, "step_ms": 250, "planner": {"algorithm": 2},
         "obstacles": [{"id": "obs01", "shape": {"radius": 1.0, "kind": "circle"},
                        "position": [5.0, 5.0], "motion": None}]}))
    facts["steps"] = steps
    return facts


def by_id(summary: dict) -> dict[str, dict]:
    return {r["id"]: r for r in summary["robots"]}


# -- per robot ------------------------------------------------------------------------------
def test_time_to_goal_ideal_waiting_and_turns_follow_the_planned_paths(tmp_path: Path) -> None:
    plans = {
        "rb01": polyline_plan((0.0, 0.0), [0, 90, 30], [3.1, 2.3, 4.05]),  # corners off-grid
        "rb02": polyline_plan((10.0, 0.0), [180, 180, 135], [2.0, 1.5, 3.3],
                              waits={1: 2.0, 2: 1.25}),  # stops, then straight on, then a turn
    }
    facts = write_folder(tmp_path, plans)
    s = by_id(summarize(load_run(tmp_path)))
    for rid, plan in plans.items():
        src, dst = plan.points[0], plan.points[-1]
        assert s[rid]["arrived"] is True
        assert s[rid]["time_to_goal_s"] == pytest.approx(facts["arrive_t"][rid])
        assert plan.end_time <= s[rid]["time_to_goal_s"] < plan.end_time + STEP_S
        assert s[rid]["ideal_s"] == pytest.approx(np.linalg.norm(dst - src) / VMAX, abs=1e-3)
        assert s[rid]["waiting_s"] == pytest.approx(waiting_time(plan))
        assert s[rid]["turns"] == turn_count(plan)
    assert s["rb01"]["turns"] == 2 and s["rb02"]["turns"] == 1
    assert s["rb02"]["waiting_s"] == pytest.approx(3.25)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-150, 150).filter(lambda a: abs(a) > 15),
                          st.floats(1.2, 6.0)), min_size=1, max_size=6),
       st.floats(0.0, 360.0))
def test_a_corner_between_two_samples_counts_once(legs, heading0) -> None:
    """Whatever the corners' angles and where they fall in a step, the sampled path has the
    plan's turns once the cut corners are restored."""
    headings = np.cumsum([heading0] + [a for a, _ in legs]).tolist()
    lengths = [2.0] + [d for _, d in legs]
    plan = polyline_plan((0.0, 0.0), headings, lengths)
    lines, arrive = sampled(plan, extra_steps=0)
    path = Trajectory([[e["t"], *e["position"]] for e in lines[:arrive + 1]])
    assert turn_count(restore_corners(path)) == turn_count(plan) == len(legs)


def test_replans_and_planning_time_percentiles(tmp_path: Path) -> None:
    plans = {"rb01": polyline_plan((0.0, 0.0), [0], [4.0]),
             "rb02": polyline_plan((0.0, 5.0), [0], [4.0])}
    ms = {"rb01": {0: 120.0, 10: 40.0, 11: 80.0, 14: 10.0}, "rb02": {0: 55.5}}
    write_folder(tmp_path, plans, plan_ms=ms)
    s = by_id(summarize(load_run(tmp_path)))
    for rid, runs in ms.items():
        values = list(runs.values())
        assert s[rid]["replans"] == len(values) - 1
        assert s[rid]["plan_ms_p50"] == pytest.approx(np.percentile(values, 50), abs=1e-3)
        assert s[rid]["plan_ms_p95"] == pytest.approx(np.percentile(values, 95), abs=1e-3)


def test_a_missing_frame_is_not_taken_for_a_stop(tmp_path: Path) -> None:
    plan = polyline_plan((0.0, 0.0), [45], [5.0])
    write_folder(tmp_path, {"rb01": plan}, missing={"rb01": [4, 5]})
    (r,) = summarize(load_run(tmp_path))["robots"]
    assert waiting_time(plan) == 0.0
    assert r["waiting_s"] == 0.0 and r["turns"] == 0


def test_a_robot_that_never_arrives(tmp_path: Path) -> None:
    plans = {"rb01": polyline_plan((0.0, 0.0), [0], [2.0])}
    write_folder(tmp_path, plans)
    mm = tmp_path / "logs" / "e0test" / "map_manager" / "map_manager.jsonl"
    mm.write_text("")
    (r,) = summarize(load_run(tmp_path))["robots"]
    assert r["arrived"] is False and r["time_to_goal_s"] is None
    assert r["ideal_s"] == pytest.approx(2.0 / VMAX)


@pytest.mark.parametrize("settings", [{"id": "rb01"}, None])
def test_a_robot_that_logs_part_of_its_settings_or_none_is_summarised_from_the_scenario(
        tmp_path: Path, settings) -> None:
    """A robot not of this project (docs/spaces.md, "Logs") may log fewer settings fields."""
    plans = {"rb01": polyline_plan((0.0, 0.0), [0], [2.0])}
    write_folder(tmp_path, plans)
    log = tmp_path / "logs" / "e0test" / "rb01" / "rb01.jsonl"
    lines = log.read_text().splitlines()
    first = [] if settings is None else [json.dumps({"event": "settings", **settings})]
    log.write_text("\n".join(first + lines[1:]) + "\n")
    (r,) = summarize(load_run(tmp_path))["robots"]
    assert r["arrived"] and r["ideal_s"] == pytest.approx(2.0 / VMAX) and r["priority"] == 1


# -- the run --------------------------------------------------------------------------------
def test_stepping_phases_collisions_and_first_sightings(tmp_path: Path) -> None:
    plans = {"rb01": polyline_plan((0.0, 0.0), [0], [6.0]),
             "rb02": polyline_plan((0.0, 4.0), [0], [3.0])}
    sight = [{"event": "detect_obstacle", "time": 3.0, "step": s, "t": s * STEP_S,
              "robot": rid, "obstacle": ob, "position": [s * 0.125, 0.0], "distance": d,
              "gap": d - 1.0}
             for s, rid, ob, d in ((2, "rb01", "obs01", 10.9), (5, "rb01", "obs02", 9.0),
                                   (3, "rb02", "obs01", 10.5))]
    facts = write_folder(tmp_path, plans, collisions=2, wall_per_step=0.05, overruns={3, 7},
                         sightings=sight)
    s = summarize(load_run(tmp_path))
    assert s["steps"] == facts["steps"]
    assert s["emulated_s"] == pytest.approx((facts["steps"] - 1) * STEP_S)
    assert s["wall_s"] == pytest.approx((facts["steps"] - 1) * 0.05)
    assert s["realtime_factor"] == pytest.approx(STEP_S / 0.05)
    assert s["overrun_steps"] == 2 and s["collisions"] == 2
    assert s["bringup_s"] == pytest.approx(4.5) and s["init_s"] == pytest.approx(5.5)
    # the end: the stop to the run's end (its last volume removed), not its last container
    assert s["teardown_s"] == 3.25 and s["finish_s"] == pytest.approx(33.5)
    assert (s["scenario"], s["algorithm"], s["mode"]) == ("synthetic", 2, "fast")
    first = {d["robot"]: d for d in s["detections"]}
    assert first["rb01"]["obstacle"] == "obs01" and first["rb01"]["step"] == 2
    assert first["rb01"]["gap"] == pytest.approx(9.9)
    assert first["rb02"]["position"] == [3 * 0.125, 0.0]
    assert len(s["detections"]) == 2


def test_write_results_and_the_command_regenerate_the_same_summary(tmp_path: Path) -> None:
    write_folder(tmp_path, {"rb01": polyline_plan((0.0, 0.0), [0, 60], [3.0, 3.0])})
    written = write_results(tmp_path, plots=False)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == written
    (tmp_path / "summary.json").unlink()
    assert main([str(tmp_path), "--no-plots"]) == 0
    assert json.loads((tmp_path / "summary.json").read_text()) == written


def test_a_folder_without_run_json_names_the_file(tmp_path: Path, capsys) -> None:
    with pytest.raises(ResultsError, match=r"run\.json: missing"):
        load_run(tmp_path)
    assert main([str(tmp_path)]) == 1
    assert "run.json" in capsys.readouterr().err


def test_step_profile_adds_up_the_robots_cpu_per_step_and_spreads_the_masters_times():
    from rune_master.results.summary import step_profile

    master = [{"event": "step", "step": k, "ms": {"spaces": 100.0 + k, "shape": 5.0}}
              for k in range(1, 101)]
    mm = [{"event": "step", "step": k, "ms": {"own": 2.0, "wait": 90.0}} for k in range(100)]
    robots = {r: [{"event": "step", "step": k, "cpu_ms": 3.0 if r == "a" else 1.0,
                   **({"plan_ms": 2.0} if k == 7 else {})} for k in range(100)]
              for r in ("a", "b")}
    p = step_profile(master, mm, robots)
    assert p["spaces_ms"]["p50"] == 150.5 and p["spaces_ms"]["max"] == 200.0
    assert p["shape_ms"] == {"p50": 5.0, "p95": 5.0, "max": 5.0}
    assert p["robots_cpu_ms"]["p50"] == 4.0
    assert p["robots_planning_ms"]["max"] == 4.0 and p["robots_planning_ms"]["p50"] == 0.0
    assert p["map_manager_wait_ms"]["p50"] == 90.0


def test_step_profile_says_where_a_robots_step_cpu_went_part_by_part():
    from rune_master.results.summary import step_profile

    robots = {r: [{"event": "step", "step": k, "cpu_ms": 0.5,
                   "cpu": {"barrier": None if k == 0 else 0.2 * (1 + (r == "b")),
                           "frame": 0.1, "update": 0.4 if k % 2 else 0.0}}
                  for k in range(10)] for r in ("a", "b")}
    parts = step_profile([], [], robots)["robot_cpu_parts"]
    assert parts["mean_ms"] == {"barrier": 0.3, "frame": 0.1, "update": 0.2}
    assert parts["total_mean_ms"] == 0.6
    assert step_profile([], [], {"a": [{"event": "step", "step": 0, "cpu_ms": 1.0}]})[
        "robot_cpu_parts"] is None


def test_the_robots_datagrams_and_what_the_channel_delivered():
    from rune_master.results.summary import application_traffic

    robots = {"rb01": [{"event": "step", "step": 0, "sent": {"rb02": 3}},
                       {"event": "step", "step": 1, "sent": {"rb02": 1}, "received": {"rb02": 2},
                        "lost": {"rb02": 1}}],
              "rb02": [{"event": "step", "step": 0, "sent": {"rb01": 4}, "received": {"rb01": 3}},
                       {"event": "hardware", "step": 0}]}
    assert application_traffic(robots) == {"sent": 8, "received": 5, "lost": 1,
                                            "delivery": 0.625}
    assert application_traffic({"rb01": []})["delivery"] is None
