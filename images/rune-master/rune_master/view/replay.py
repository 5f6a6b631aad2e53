"""The view of a finished run, from its results folder alone (``rune view results/DIR``).

The folder has what the live view showed, step by step, if not in one place:

* the steps, their emulated time, wall time (so the real-time factor), overruns, late
  releases, live spaces and arrivals: the master's ``step`` events (``master.jsonl``); paused
  or not: its ``state`` events; the faults in force: its ``fault`` events;
* every robot's position and state at each step: the robot's own ``step`` lines (its GPS is
  the Map Manager's ground truth at t_k); arrivals, robots out of the run and collisions: the
  Map Manager's log (and the master's ``space_failed``);
* the links: not logged per pair (n² numbers a step), so they are computed again with the run's
  own WLAN model (``scenario.json``'s environment and seed, the same QOMET code the master ran)
  from the logged positions, with every robot pair allowed, the robots out of the run silenced,
  and the partition, isolate and link faults laid on from the master's ``fault`` events, as the
  fault injector lays them on the ΔQ table. The user's ``PUT …/links`` overrides are not in the
  logs, nor are the CONDUITs (the results folder has no RUNE definition), so a pair they cut
  shows as the radio had it.

The frames are those of the live view (:mod:`.frames`), made once when the folder is read: a
full frame, then one delta per step; the page keeps them and seeks with a slider.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rune_master.deltaq_table import DeltaQTable, wlan_model
from rune_master.results.files import RunFiles, load_run
from rune_master.view.frames import (
    ARRIVED,
    FAILED,
    ROBOT_STATES,
    LinkOrder,
    Scene,
    Snapshot,
    delta_frame,
    full_frame,
    positions_of,
    rtf,
)
from rune_master.view.live import RTF_STEPS
from runespace.scenario import Scenario


class Replay:
    """A results folder's scene, every step's frame and the run's facts for the page."""

    def __init__(self, folder: Path, links: bool = True) -> None:
        self.folder = Path(folder)
        files = load_run(self.folder)
        self.run = files.run
        self.experiment = str(files.run.get("experiment") or "run")
        self.scenario = Scenario.from_json(files.scenario)
        self.scene = Scene.of(self.scenario)
        self.frames = _frames(files, self.scenario, self.scene, links)
        last = [e for e in files.master if e.get("event") == "step"][-1:]
        self.arrived = int(last[0].get("arrived") or 0) if last else 0

    @property
    def steps(self) -> int:
        return len(self.frames) - 1

    def scene_json(self) -> dict:
        return self.scene.to_json("replay", experiment=self.experiment, steps=self.steps,
                                  state=self.run.get("state"), why=self.run.get("why"),
                                  folder=str(self.folder))

    def status(self) -> dict:
        """The experiment as ``GET /v1/experiments`` lists it (the fields the list page
        shows)."""
        last = self.frames[-1]
        return {"id": self.experiment, "state": self.run.get("state"), "why": self.run.get("why"),
                "step": last.get("k", -1), "emulated_s": last.get("t", 0.0),
                "mode": self.run.get("mode"), "results": str(self.folder),
                "robots_arrived": self.arrived,
                "scenario": self.scene.name, "replay": True}

    def frames_json(self) -> bytes:
        return json.dumps({"frames": self.frames}, separators=(",", ":")).encode()


def _first_steps(events: list[dict], kind: str, key: str) -> dict[str, int]:
    out: dict[str, int] = {}
    for e in events:
        if e.get("event") == kind and isinstance(e.get("step"), int) and e.get(key):
            out.setdefault(str(e[key]), e["step"])
    return out


def _frames(files: RunFiles, scenario: Scenario, scene: Scene, with_links: bool) -> list[dict]:
    steps = [e for e in files.master if e.get("event") == "step"
             and isinstance(e.get("step"), int)]
    # the robots' own logs: step → (position, state) for each robot
    logged: dict[int, dict[str, tuple[tuple[float, float], str | None]]] = {}
    for rid, log in files.robots.items():
        for e in log:
            if e.get("event") == "step" and isinstance(e.get("step"), int) and e.get("position"):
                x, y = e["position"][:2]
                logged.setdefault(e["step"], {})[rid] = ((float(x), float(y)), e.get("state"))
    arrival = _first_steps(files.map_manager, "arrival", "robot")
    out = _first_steps(files.map_manager, "robot_out", "robot")
    for space, k in _first_steps(files.master, "space_failed", "space").items():
        if space in scene.index:
            out[space] = min(k, out.get(space, k))
    collisions = sorted(e["step"] for e in files.map_manager
                        if e.get("event") == "collision" and isinstance(e.get("step"), int))
    info_at = _info(files.master)
    faults: dict[int, list[dict]] = {}
    for e in files.master:
        if e.get("event") == "fault" and isinstance(e.get("step"), int):
            faults.setdefault(e["step"], []).append(e)
    leave = scenario.on_arrival == "leave"
    ids = list(scene.robots)
    table = DeltaQTable(wlan_model(scenario, ids), ids, {r: ids for r in ids},
                        np.random.default_rng(scenario.seed)) if with_links and ids else None
    links = LinkOrder(scene)

    snap = scene.initial()
    frames = [full_frame(snap)]
    raw = dict(zip(ids, scene.source, strict=True))  # metres, as logged: the model's input
    times: list[tuple[float, float]] = []
    overruns, shown = 0, {}
    for e in steps:
        k, t = e["step"], float(e.get("t", 0.0))
        here = logged.get(k, {})
        raw.update({r: p for r, (p, _) in here.items()})
        xy = positions_of(scene, {r: p for r, (p, _) in here.items()}, snap.xy)
        state = snap.state.copy()
        for r, (_, st) in here.items():
            if st in ROBOT_STATES:
                state[scene.index[r]] = ROBOT_STATES[st]
        gone = {r for r, at in out.items() if at <= k}
        for r in ids:
            if r in gone:
                state[scene.index[r]] = FAILED
            elif arrival.get(r, k + 1) <= k:
                state[scene.index[r]] = ARRIVED
        level = snap.links
        if table is not None:
            # as the Map Manager reports them: a robot that arrived and left is not in the field
            present = {r: raw[r] for r in ids if not (leave and arrival.get(r, k + 1) < k)}
            for f in faults.get(k, []):  # before the step's ΔQ, as the engine's hook does
                fid = str(f.get("fault"))
                if f.get("outcome") == "applied" and (pairs := fault_pairs(f, ids)):
                    table.set_fault(fid, pairs)
                elif f.get("outcome") in ("healed", "failed", "skipped"):
                    table.clear_fault(fid)
            table.update(present, {})
            table.silence(sorted(gone))
            level = links.levels(table.snapshot(), present)
        if isinstance(e.get("wall"), int | float):
            times = [*times[-RTF_STEPS:], (t, float(e["wall"]))]
        overruns += bool(e.get("overrun"))
        cur = Snapshot(step=k, t=t, xy=xy, state=state, links=level,
                       obstacles=scene.obstacle_xy(t), rtf=rtf(times))
        frame = delta_frame(snap, cur)
        info = {"late": e.get("late", 0), "overruns": overruns, "live": e.get("live"),
                "arrived": e.get("arrived"),
                "collisions": int(np.searchsorted(collisions, k, side="right")),
                **info_at.get(k, {})}
        changed = {key: v for key, v in info.items() if shown.get(key) != v}
        if changed:
            frame["info"] = changed
            shown = info
        if e.get("link") is not None:
            frame["watch"] = e["link"]
        frames.append(frame)
        snap = cur
    watch = next((e for e in files.master if e.get("event") == "link_watch"), None)
    if watch is not None:
        frames[0]["watch_pair"] = [watch.get("src"), watch.get("dst")]
    return frames


CUT = {"loss": 1.0, "bandwidth_bps": 0.0}  # what a partition or an isolation sets


def fault_pairs(event: dict, robots: list[str]) -> dict[tuple[str, str], dict[str, float]]:
    """The ordered robot pairs a journal line's fault holds, with the ΔQ fields it forces (as
    ``rune_master.faults`` lays them on the ΔQ table)."""
    kind, known = event.get("kind"), set(robots)
    if kind == "isolate":
        targets = [t for t in event.get("targets") or [] if t in known]
        return {pair: CUT for a in targets for b in robots if a != b
                for pair in ((a, b), (b, a))}
    if kind == "partition":
        side = {r: g for g, group in enumerate(event.get("groups") or []) for r in group
                if r in known}
        return {(a, b): CUT for a in side for b in side if side[a] != side[b]}
    link = event.get("link") or {}
    if kind == "link" and link.get("src") in known and link.get("dst") in known:
        fields = {k: float(link[k]) for k in ("loss", "delay_ms", "jitter_ms", "bandwidth_bps")
                  if link.get(k) is not None}
        pairs = [(link["src"], link["dst"])]
        if link.get("both"):
            pairs.append((link["dst"], link["src"]))
        return {pair: fields for pair in pairs} if fields else {}
    return {}


def _info(master: list[dict]) -> dict[int, dict]:
    """Per step: the run's state (paused if it was paused before the next step) and the faults
    in force, from the master's events in the order they happened."""
    out: dict[int, dict] = {}
    state, in_force = "running", {}
    last: int | None = None
    for e in master:
        kind = e.get("event")
        if kind == "state":
            state = e.get("state") or state
            if last is not None and state == "paused":
                out[last]["paused"] = True
        elif kind == "fault":
            fid = str(e.get("fault"))
            if e.get("outcome") == "applied":
                targets = ", ".join(str(t) for t in e.get("targets") or [])
                in_force[fid] = f"{fid}: {e.get('description', '')}" + (
                    f" ({targets})" if targets else "")
            elif e.get("outcome") in ("healed", "failed", "skipped"):
                in_force.pop(fid, None)
        elif kind == "step" and isinstance(e.get("step"), int):
            last = e["step"]
            out[last] = {"state": state, "paused": state == "paused",
                         "faults": list(in_force.values())}
    if last is not None:  # how it ended (stopping, stopped, failed) shows with the last step
        out[last]["state"] = state
    return out
