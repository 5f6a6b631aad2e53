"""``summary.json``: one run in numbers, computed from its results folder only.

Per robot it gives what the thesis' chapter 7 compares — time from source to destination
against the ideal straight line at top speed (Figure 7.1), waiting time and turns (Figures
7.2/7.3) — plus the planner's effort (re-plans and planning time), and for the run the step
engine's health (steps, emulated against wall time, overruns), collisions, and the sightings
the scenario checks rely on (where each robot first saw an obstacle or a neighbour).

A robot's path is what the Map Manager moved it along: its GPS position at every step
(``[t, x, y]``, the robot's own step log) up to its arrival. Waiting and turns are the planner's
own measures (:mod:`runespace.metrics`) applied to that path. One care is needed for turns:
a corner of the planned path that falls between two samples is cut by one chord, so the heading
changes twice (two halves of the turn, each of which may or may not pass the threshold). Such a
chord — two consecutive bends turning the same way, with straight motion on both sides — is
put back to its corner (the intersection of the straight parts) before counting; a corner that
falls on a sample, a re-plan (which starts from a sample) and stops need no repair.

The faults of the run (``faults``) come from its journal, ``faults.jsonl``: how many were
injected (distinct ids) and how many were applied, healed, skipped or failed (a fault counts
once per outcome it reached; a healed fault was applied), the same per kind, every interval a
fault was in force (applied → healed, ``to_step`` None when it never was: a kill, or a fault the
run's end left in force unhealed), and every fault's last outcome and why. The journal's torn
or malformed lines are skipped and counted (``unreadable_lines``).
"""

from __future__ import annotations

import math
from collections import Counter
from datetime import datetime

import numpy as np

from rune_master.results.capture import capture_summary
from rune_master.results.files import FAULT_OUTCOMES, RunFiles
from rune_master.results.programs import programs_summary
from runespace.metrics import STATIONARY_EPS_M, path_length, turn_count, waiting_time
from runespace.trajectory import Trajectory

#: A heading change below this (radians) is straight motion (float noise of the interpolation).
BEND_EPS_RAD = 1e-4


# -- a robot's path -------------------------------------------------------------------------
def executed_path(log: list[dict], arrival_t: float | None,
                  arrival_xy: tuple[float, float] | None) -> Trajectory | None:
    """``[t, x, y]`` of every step the robot knew its position, up to its arrival."""
    missing = {e["step"] for e in log if e.get("event") == "frame_missing"}
    rows = [[e["t"], *e["position"]] for e in log
            if e.get("event") == "step" and e["step"] not in missing
            and (arrival_t is None or e["t"] <= arrival_t)]
    if arrival_t is not None and arrival_xy is not None and (not rows or rows[-1][0] < arrival_t):
        rows.append([arrival_t, *arrival_xy])
    if not rows:
        return None
    rows.sort(key=lambda r: r[0])
    return Trajectory(rows)


def _heading_changes(points: np.ndarray) -> np.ndarray:
    d = np.diff(points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.angle(np.exp(1j * np.diff(h)))  # at the interior vertices 1 … n-2


def _intersection(a0, a1, b0, b1) -> np.ndarray | None:
    """Where the line a0→a1 meets the line b0→b1 (None when parallel)."""
    da, db = a1 - a0, b1 - b0
    det = da[0] * (-db[1]) - da[1] * (-db[0])
    if abs(det) < 1e-12:
        return None
    s = ((b0[0] - a0[0]) * (-db[1]) - (b0[1] - a0[1]) * (-db[0])) / det
    return a0 + s * da


def restore_corners(path: Trajectory, eps_m: float = STATIONARY_EPS_M) -> Trajectory:
    """The sampled path with every corner-cutting chord put back to its corner (see above)."""
    w = path.waypoints
    keep = np.concatenate([[True], np.linalg.norm(np.diff(w[:, 1:], axis=0), axis=1) >= eps_m])
    w = w[keep]  # stops skipped: turns are counted between moving segments only
    if len(w) < 4:
        return Trajectory(w)
    change = _heading_changes(w[:, 1:])
    bent = np.concatenate([[False], np.abs(change) > BEND_EPS_RAD, [False]])  # per vertex
    out, j = [w[0]], 1
    while j < len(w) - 1:
        chord = (bent[j] and bent[j + 1] and j + 2 < len(w) and not bent[j - 1]
                 and not bent[j + 2] and np.sign(change[j - 1]) == np.sign(change[j]))
        corner = _intersection(w[j - 1, 1:], w[j, 1:], w[j + 1, 1:], w[j + 2, 1:]) \
            if chord else None
        if corner is not None:
            out.append(np.array([(w[j, 0] + w[j + 1, 0]) / 2, *corner]))
            j += 2
        else:
            out.append(w[j])
            j += 1
    out.extend(w[j:])
    return Trajectory(np.array(out))


# -- per robot --------------------------------------------------------------------------------
def _percentile(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if values else None


def _traffic(log: list[dict], name: str) -> int:
    return sum(sum(e.get(name, {}).values()) for e in log if e.get("event") == "step")


def robot_summary(robot: dict, log: list[dict], arrival: dict | None) -> dict:
    """One robot's row: ``robot`` is its scenario entry (source, destination, max velocity)."""
    # what the robot logged it was told, over its scenario entry: a robot not of this project
    # may log fewer of the fields, or no settings line at all (docs/spaces.md, "Logs")
    settings = {**robot, **next((e for e in log if e.get("event") == "settings"), {})}
    src, dst = settings["source"], settings["destination"]
    vmax = float(settings["max_velocity"])
    steps = [e for e in log if e.get("event") == "step"]
    start_t = steps[0]["t"] if steps else 0.0
    arrival_t = arrival["t"] if arrival else None
    path = executed_path(log, arrival_t, tuple(arrival["position"]) if arrival else None)
    plans = [e for e in steps if "plan_ms" in e]
    plan_ms = [float(e["plan_ms"]) for e in plans]
    return {
        "id": robot["id"], "priority": settings.get("priority"),
        "arrived": arrival is not None,
        "time_to_goal_s": round(arrival_t - start_t, 3) if arrival_t is not None else None,
        "ideal_s": round(math.dist(src, dst) / vmax, 3),
        "waiting_s": round(waiting_time(path), 3) if path else 0.0,
        "turns": turn_count(restore_corners(path)) if path else 0,
        "path_m": round(path_length(path), 3) if path else 0.0,
        "straight_m": round(math.dist(src, dst), 3),
        "replans": max(len(plans) - 1, 0),
        "plan_failures": sum(1 for e in plans if e.get("found") is False),
        "plan_ms_p50": _percentile(plan_ms, 50), "plan_ms_p95": _percentile(plan_ms, 95),
        "sent": _traffic(log, "sent"), "received": _traffic(log, "received"),
        "lost": _traffic(log, "lost"),
    }


# -- the run ----------------------------------------------------------------------------------
def first_sightings(mm: list[dict], kind: str, other: str) -> list[dict]:
    """The first ``kind`` event of every robot: when, where it was and how far the other was."""
    seen: dict[str, dict] = {}
    for e in mm:
        if e.get("event") == kind and e["robot"] not in seen:
            seen[e["robot"]] = {"robot": e["robot"], other: e[other], "step": e["step"],
                                "t": e["t"], "position": e["position"],
                                "distance": e["distance"],
                                **({"gap": e["gap"]} if "gap" in e else {})}
    return sorted(seen.values(), key=lambda d: (d["t"], d["robot"]))


def stepping(master: list[dict]) -> dict:
    """The step phase: step count, emulated and wall span, their ratio, overruns."""
    steps = [e for e in master if e.get("event") == "step"]
    if not steps:
        return {"steps": 0, "emulated_s": 0.0, "wall_s": 0.0, "realtime_factor": None,
                "overrun_steps": 0, "late_steps": 0, "master_cpu_ms_per_step": None}
    emulated = steps[-1]["t"] - steps[0]["t"]
    wall = steps[-1]["wall"] - steps[0]["wall"]
    finished = next((e for e in master if e.get("event") == "finished"), {})
    cpu = finished.get("master_cpu_s")
    return {"steps": len(steps), "emulated_s": round(emulated, 3), "wall_s": round(wall, 3),
            "realtime_factor": round(emulated / wall, 3) if wall > 0 else None,
            "overrun_steps": sum(1 for e in steps if e.get("overrun")),
            "late_steps": steps[-1].get("late", 0),
            "master_cpu_ms_per_step": (round(cpu * 1e3 / len(steps), 3)
                                       if cpu is not None else None)}


def _spread(values: list[float]) -> dict | None:
    if not values:
        return None
    return {"p50": _percentile(values, 50), "p95": _percentile(values, 95),
            "max": round(float(max(values)), 3)}


def step_profile(master: list[dict], mm: list[dict], robots: dict[str, list[dict]]) -> dict:
    """Where a step's wall time goes, in ms per step (p50, p95, max over the steps).

    ``spaces``: release → last arrival (the spaces' work; the critical path of a step);
    ``shape``: ΔQ and the shaper. Inside ``spaces``, the Map Manager's own work and its wait for
    the robots' reports, and the CPU the robots used together (on c cores, more than c·Δ of it
    cannot fit in a step of Δ).
    """
    steps = [e for e in master if e.get("event") == "step" and "ms" in e]
    mm_steps = [e["ms"] for e in mm if e.get("event") == "step" and "ms" in e]
    robot_cpu: dict[int, float] = {}
    planning: dict[int, float] = {}
    parts: dict[str, list[float]] = {}
    for log in robots.values():
        for e in log:
            if e.get("event") == "step" and "cpu_ms" in e:
                robot_cpu[e["step"]] = robot_cpu.get(e["step"], 0.0) + e["cpu_ms"]
                planning[e["step"]] = planning.get(e["step"], 0.0) + e.get("plan_ms", 0.0)
                for part, ms in (e.get("cpu") or {}).items():
                    if ms is not None:
                        parts.setdefault(part, []).append(ms)
    return {
        "spaces_ms": _spread([e["ms"]["spaces"] for e in steps]),
        "shape_ms": _spread([e["ms"]["shape"] for e in steps]),
        "map_manager_own_ms": _spread([m["own"] for m in mm_steps if "own" in m]),
        "map_manager_wait_ms": _spread([m["wait"] for m in mm_steps if "wait" in m]),
        "robots_cpu_ms": _spread(list(robot_cpu.values())),
        "robots_planning_ms": _spread(list(planning.values())),
        "robot_cpu_parts": robot_cpu_parts(parts),
    }


def robot_cpu_parts(parts: dict[str, list[float]]) -> dict | None:
    """One robot's CPU in one step, part by part (the robots' step lines' ``cpu``): the mean
    in ms over every robot and step, and the mean of the whole (the parts' means added)."""
    if not parts:
        return None
    means = {part: round(sum(v) / len(v), 4) for part, v in parts.items()}
    return {"mean_ms": means, "total_mean_ms": round(sum(means.values()), 4)}


def application_traffic(robots: dict[str, list[dict]]) -> dict:
    """The robots' datagrams to each other over the whole run (their step lines' ``sent``,
    ``received`` and ``lost``), and ``delivery``, received ÷ sent: what the emulated WLAN let
    through. A run whose delivery is far below the model's is one whose robots did not hear
    each other (a broken host: the ARP table too small for every pair drops datagrams)."""
    totals = {"sent": 0, "received": 0, "lost": 0}
    for log in robots.values():
        for e in log:
            if e.get("event") == "step":
                for key in totals:
                    totals[key] += sum((e.get(key) or {}).values())
    delivery = round(totals["received"] / totals["sent"], 4) if totals["sent"] else None
    return {**totals, "delivery": delivery}


def flow_series(scenario: dict, robots: dict[str, list[dict]]) -> dict[str, dict]:
    """Each watched flow (``network.flows``) step by step: the steps its source sent a probe
    at, and per probe that arrived the step it was sent at, its delay and its hops (the
    destination's step lines: ``flow_sent``, ``flow_received``)."""
    series: dict[str, dict] = {}
    for f in (scenario.get("network") or {}).get("flows", []):
        name = f"{f['source']}>{f['destination']}"
        sent = sorted(e["step"] for e in robots.get(f["source"], [])
                      if e.get("event") == "step" and name in (e.get("flow_sent") or []))
        got: dict[int, tuple[float, int | None]] = {}
        for e in robots.get(f["destination"], []):
            if e.get("event") == "step":
                for flow, step, delay, hops in e.get("flow_received") or []:
                    if flow == name:
                        got.setdefault(int(step), (float(delay), hops))
        series[name] = {"sent": sent, "received": dict(sorted(got.items()))}
    return series


def flow_summary(series: dict[str, dict]) -> dict[str, dict]:
    """Per watched flow: probes sent and received, delivery, one-way delay, and hops (how many
    probes took each count of hops: more than one is a relayed route)."""
    out = {}
    for name, s in series.items():
        got = s["received"].values()
        delays = [d for d, _ in got]
        hops = Counter(h for _, h in got if h is not None)
        sent = len(s["sent"])
        out[name] = {"sent": sent, "received": len(s["received"]),
                     "delivery": round(len(s["received"]) / sent, 4) if sent else None,
                     "delay_ms": _spread(delays),
                     "hops": {str(h): n for h, n in sorted(hops.items())},
                     "relayed": sum(n for h, n in hops.items() if h > 1)}
    return out


def hello_summary(master: list[dict], robots: dict[str, list[dict]]) -> dict | None:
    """The robots' broadcast hellos (``network.hello_hz``): sent, heard (one hello counts once
    per robot that heard it), and on the watched pair the hellos its receiver heard against
    what the model's loss at each step gave it to expect (the per-receiver medium's fidelity on
    broadcast). None: no robot sent one."""
    sent = {r: {e["step"] for e in log if e.get("event") == "step" and e.get("hello_sent")}
            for r, log in robots.items()}
    if not any(sent.values()):
        return None
    heard = sum(sum((e.get("hello_heard") or {}).values()) for log in robots.values()
                for e in log if e.get("event") == "step")
    out: dict = {"sent": sum(map(len, sent.values())), "heard": heard, "watched": None}
    watch = next(((e["src"], e["dst"]) for e in master if e.get("event") == "link_watch"),
                 None)
    if watch is not None:
        src, dst = watch
        link = {e["step"]: e["link"] for e in master if e.get("event") == "step" and "link" in e}
        expected = sum(1.0 - link[k]["loss"] for k in sent.get(src, ())
                       if k in link and link[k]["linked"])
        got = sum((e.get("hello_heard") or {}).get(src, 0) for e in robots.get(dst, [])
                  if e.get("event") == "step")
        out["watched"] = {"src": src, "dst": dst, "sent": len(sent.get(src, ())),
                          "expected": round(expected, 2), "heard": got,
                          "err_pct": round(100.0 * abs(got - expected) / expected, 2)
                          if expected else None}
    return out


def usage_summary(usage: dict | None, robots: set[str]) -> dict | None:
    """The containers' own counters over the stepping (run.json ``usage``): per robot, the mean
    CPU per step and resident memory; the other spaces by name."""
    if not usage or not usage.get("spaces"):
        return None
    spaces = usage["spaces"]
    mine = [v for s, v in spaces.items() if s in robots]
    mems = [v["rss_mib"] for v in mine if v.get("rss_mib") is not None]
    return {
        "steps": usage.get("steps"), "robots": len(mine),
        "robot_cpu_ms_per_step": (round(sum(v["cpu_ms_per_step"] for v in mine) / len(mine), 4)
                                  if mine else None),
        "robot_cpu_ms_per_step_max": (max(v["cpu_ms_per_step"] for v in mine)
                                      if mine else None),
        "mem_mib_per_robot": round(sum(mems) / len(mems), 2) if mems else None,
        "mem_mib_per_robot_max": max(mems) if mems else None,
        "others": {s: v for s, v in spaces.items() if s not in robots},
    }


def phases(master: list[dict], run: dict) -> dict:
    """Bring-up (starting → running), the spaces' initialisation (running → step 0), and the
    end: ``finish_s`` from the stop (state ``stopping``) to the run's end (``ended``: every
    container, network and volume removed; in a run folder without it, the last container
    removed), of which ``teardown_s`` is what was left to remove once the spaces had stopped
    (each space's container goes as soon as its logs are out)."""
    def at(pred) -> float | None:
        return next((e["time"] for e in master if pred(e)), None)

    starting = at(lambda e: e.get("event") == "state" and e.get("state") == "starting")
    running = at(lambda e: e.get("event") == "state" and e.get("state") == "running")
    first = at(lambda e: e.get("event") == "step")
    stopping = at(lambda e: e.get("event") == "state" and e.get("state") == "stopping")
    removed = [e["time"] for e in master
               if e.get("event") == "progress" and e.get("what") == "removing"]
    ended = (datetime.fromisoformat(run["ended"]).timestamp() if run.get("ended")
             else removed[-1] if removed else None)
    return {"bringup_s": round(running - starting, 3) if starting and running else None,
            "init_s": round(first - running, 3) if running and first else None,
            "finish_s": round(ended - stopping, 3) if stopping and ended else None,
            "teardown_s": run.get("teardown_s")}


#: The kinds of fault, in the order the summary and the plots list them.
FAULT_KINDS = ("kill", "pause", "partition", "isolate", "link")


def _t(v) -> float:
    return round(float(v), 3)


def fault_summary(journal: list[dict], unreadable: int = 0, step_s: float = 0.25) -> dict:
    """The ``faults`` section from the journal's transitions (in the order they were written)."""
    lines: dict[str, list[dict]] = {}
    for e in journal:
        lines.setdefault(e["fault"], []).append(e)
    intervals: list[dict] = []
    open_: dict[str, dict] = {}
    for e in journal:
        fid = e["fault"]
        if e["outcome"] == "applied":
            open_[fid] = {"fault": fid, "kind": e["kind"], "description": e.get("description"),
                          "targets": e["targets"], "from_step": e["step"], "from_t": _t(e["t"]),
                          "to_step": None, "to_t": None}
            intervals.append(open_[fid])
        elif e["outcome"] == "healed":
            span = open_.pop(fid, None)
            if span is None and isinstance(e.get("applied_step"), int):  # its applied line lost
                span = {"fault": fid, "kind": e["kind"], "description": e.get("description"),
                        "targets": e["targets"], "from_step": e["applied_step"],
                        "from_t": _t(e["applied_step"] * step_s)}
                intervals.append(span)
            if span is not None:
                span.update(to_step=e["step"], to_t=_t(e["t"]))
    intervals.sort(key=lambda i: i["from_step"])  # stable: journal order within a step
    reached = {fid: {e["outcome"] for e in ls} for fid, ls in lines.items()}
    for got in reached.values():
        if "healed" in got:
            got.add("applied")
    kind_of = {fid: ls[0]["kind"] for fid, ls in lines.items()}
    order = {k: i for i, k in enumerate(FAULT_KINDS)}
    kinds = sorted(set(kind_of.values()), key=lambda k: (order.get(k, len(order)), k))

    def count(ids) -> dict:
        return {o: sum(1 for fid in ids if o in reached[fid]) for o in FAULT_OUTCOMES}

    last = [{"fault": fid, "kind": kind_of[fid], "description": ls[-1].get("description"),
             "targets": next((e["targets"] for e in reversed(ls) if e["targets"]), []),
             "outcome": ls[-1]["outcome"], "why": ls[-1].get("why"), "step": ls[-1]["step"],
             "t": _t(ls[-1]["t"]), "where": ls[-1].get("where")} for fid, ls in lines.items()]
    return {"injected": len(lines), **count(lines),
            "by_kind": {k: count([f for f in lines if kind_of[f] == k]) for k in kinds},
            "intervals": intervals, "list": last, "unreadable_lines": unreadable}


def faults_line(summary: dict) -> str | None:
    """``faults: 7 injected, 7 applied, 5 healed, 0 skipped, 0 failed`` (None: no faults)."""
    f = summary.get("faults") or {}
    if not f.get("injected") and not f.get("unreadable_lines"):
        return None
    text = f"faults: {f['injected']} injected, " + ", ".join(f"{f[o]} {o}"
                                                              for o in FAULT_OUTCOMES)
    if f.get("unreadable_lines"):
        text += f" ({f['unreadable_lines']} unreadable lines in faults.jsonl)"
    return text


def summarize(files: RunFiles) -> dict:
    run, scenario, mm = files.run, files.scenario, files.map_manager
    arrivals = {}
    for e in mm:
        if e.get("event") == "arrival":
            arrivals.setdefault(e["robot"], e)
    collisions = [e for e in mm if e.get("event") == "collision"]
    robots = [robot_summary(r, files.robots.get(r["id"], []), arrivals.get(r["id"]))
              for r in scenario.get("robots", [])]
    for r, entry in zip(robots, scenario.get("robots", []), strict=True):
        r["log"] = r["id"] not in files.logs_missing  # False: its own measures are not known
        r["free"] = bool(entry.get("free"))  # a free-running space: its program's own way
    # the Map Manager's log is where arrivals and collisions are: without it they are unknown,
    # not zero
    world_known = files.map_manager_name not in files.logs_missing
    step_s = scenario.get("step_ms", 250) / 1000.0
    return {
        "scenario": run.get("scenario", scenario.get("name")), "experiment": run.get("experiment"),
        "algorithm": run.get("algorithm", scenario.get("planner", {}).get("algorithm")),
        "planner_setting": run.get("planner_setting",
                                   scenario.get("planner", {}).get("setting", "project")),
        "seed": run.get("seed", scenario.get("seed")),
        "mode": run.get("mode", scenario.get("mode")), "state": run.get("state"),
        "why": run.get("why"), "step_s": step_s,
        **stepping(files.master), **phases(files.master, run),
        "profile": {**step_profile(files.master, mm, files.robots),
                    "agent_apply_ms": _spread((run.get("agents") or {}).get("apply_ms") or [])},
        "memory": run.get("memory"),
        "usage": usage_summary(run.get("usage"), {r["id"] for r in scenario.get("robots", [])}),
        "application": application_traffic(files.robots),
        "flows": flow_summary(flow_series(scenario, files.robots)),
        "hellos": hello_summary(files.master, files.robots),
        "capture": capture_summary(files.folder, files.robots),
        "placement": run.get("placement"),
        "nodes_lost": {node: {"why": why, "spaces": (run.get("placement") or {}).get(node, [])}
                       for node, why in (run.get("nodes_lost") or {}).items()},
        "logs_missing": files.logs_missing,
        # out of the run, and why (a missed barrier, another protocol version: docs/spaces.md)
        "spaces_failed": {str(k): str(v) for k, v in (run.get("spaces_failed") or {}).items()},
        "collisions": len(collisions) if world_known else None,
        "arrived": sum(r["arrived"] for r in robots) if world_known else None,
        "robot_count": len(robots),
        "robots": robots,
        "detections": first_sightings(mm, "detect_obstacle", "obstacle"),
        "neighbour_detections": first_sightings(mm, "detect_neighbourhood", "neighbour"),
        "faults": fault_summary(files.faults, files.faults_unreadable, step_s),
        # free-running spaces: which exited early (code, when), what their programs measured
        "spaces_exited": dict(run.get("spaces_exited") or {}),
        "programs": programs_summary(files.folder / "logs" / str(run.get("experiment", "")),
                                     scenario, files.master, step_s),
    }
