"""The live view's test support: synthetic results folders, and the page's frame decoder in Python.

:func:`write_run` writes what a finished run leaves (``run.json``, ``scenario.json``, the
master's, the Map Manager's and every robot's JSON-lines logs), for robots that drive straight
from source to destination at top speed; :class:`Decoded` applies frames as ``view.js`` does.
Test support, not product code.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from rune_master.definitions import read_scenario
from rune_master.view.frames import LOSS_LEVELS
from runespace.scenario import Scenario

WALL0 = 1_800_000_000.0

THREE = """
name: three
environment: {preset: indoor, sigma: 0.0}
robots:
  - {id: rb01, priority: 1, source: [0.0, 0.0], destination: [30.0, 0.0]}
  - {id: rb02, priority: 2, source: [0.0, 5.0], destination: [30.0, 5.0]}
  - {id: rb03, priority: 3, source: [0.0, 10.0], destination: [30.0, 10.0]}
obstacles:
  - {id: disc, position: [10.0, 20.0], radius: 1.0, moving: {waypoints: [[20.0, 20.0]], speed: 1.0}}
  - {id: desk, shape: box, position: [15.0, -5.0], width: 2.0, height: 1.0, angle_deg: 30}
  - {id: wall, shape: polygon, points: [[-5, -5], [-4, -5], [-4, 15], [-5, 15]]}
"""

# scenario 2's two robots, crossing head-on (the run is synthetic: they drive straight through)
PAIR = """
name: scenario2
environment: {preset: indoor}
robot_defaults: {radius: 1.0, max_velocity: 0.5}
robots:
  - {id: rb01, priority: 1, source: [-20.0, 20.0], destination: [20.0, -20.0]}
  - {id: rb02, priority: 2, source: [20.0, -20.0], destination: [-20.0, 20.0]}
"""


@dataclass(frozen=True)
class PlannedReport:
    """A WorldReport with the field the live view can draw once the Map Manager sends it:
    ``plans``, robot → ``[[t, x, y], …]`` for the robots whose trajectory changed."""

    positions: dict
    velocities: dict = field(default_factory=dict)
    arrived: list = field(default_factory=list)
    collisions: int = 0
    plans: dict = field(default_factory=dict)


def scenario_of(text: str) -> Scenario:
    return read_scenario(text, "<test>").scenario


def grid_scenario(n: int = 100, spacing: float = 8.0, preset: str = "outdoor",
                  seed: int = 3) -> str:
    """``n`` robots on a square grid ``spacing`` m apart, each bound for another grid point (a
    fixed permutation, so the paths cross), in one scenario's YAML."""
    import numpy as np

    side = math.ceil(math.sqrt(n))
    grid = [((i % side) * spacing, (i // side) * spacing) for i in range(n)]
    perm = np.random.default_rng(seed).permutation(n)
    robots = "\n".join(
        f"  - {{id: rb{i + 1:03d}, priority: {i + 1}, source: [{grid[i][0]}, {grid[i][1]}], "
        f"destination: [{grid[perm[i]][0]}, {grid[perm[i]][1]}]}}" for i in range(n))
    return (f"name: grid{n}\nenvironment: {{preset: {preset}}}\nmode: fast\n"
            f"obstacles:\n  - {{id: pillar, position: [{spacing / 2}, {spacing / 2}], "
            f"radius: 1.0}}\nrobots:\n{robots}\n")


def moving_world(scenario, steps: int):
    """(WorldReport, ΔQ) per step: every robot straight at its destination at 0.5 m/s, ΔQ from
    the real WLAN model (the outdoor preset's shadowing draws anew each step)."""
    import numpy as np

    from rune_master.step.deltaq import DeltaQTable, wlan_model
    from runespace.protocol import WorldReport

    ids = list(scenario.robot_ids)
    table = DeltaQTable(wlan_model(scenario, ids), ids, {r: ids for r in ids},
                        np.random.default_rng(0))
    pos = np.array([r.source for r in scenario.robots])
    dst = np.array([r.destination for r in scenario.robots])
    out = []
    for _ in range(steps):
        d = dst - pos
        dist = np.linalg.norm(d, axis=1, keepdims=True)
        v = np.where(dist > 0.125, d / np.maximum(dist, 1e-9) * 0.5, 0.0)
        world = WorldReport(positions={r: tuple(p) for r, p in zip(ids, pos.tolist(),
                                                                     strict=True)},
                            velocities={r: tuple(x) for r, x in zip(ids, v.tolist(),
                                                                     strict=True)})
        table.update(world.positions, world.velocities)
        out.append((world, table.snapshot()))
        pos = pos + v * 0.25
    return out


def _line(event: str, **fields) -> str:
    return json.dumps({"event": event, **fields}) + "\n"


def write_run(folder: Path, scenario_text: str, experiment: str = "eview0001",
              steps: int | None = None, pause_after: int | None = None,
              out: dict[str, int] | None = None) -> Path:
    """A results folder of a run whose robots drive straight to their destinations.

    ``steps``: how many (default: until every robot arrived, plus one); ``pause_after``: a
    pause and a resume between that step and the next; ``out``: robot → the step it failed.
    """
    scenario = scenario_of(scenario_text)
    step_s = scenario.step_s
    out = out or {}
    logs = folder / "logs" / experiment
    paths: dict[str, list[tuple[float, float]]] = {}
    arrivals: dict[str, int] = {}
    longest = 0
    for r in scenario.robots:
        (sx, sy), (dx, dy) = r.source, r.destination
        dist = math.hypot(dx - sx, dy - sy)
        need = math.ceil(dist / (r.max_velocity * step_s) - 1e-9)
        arrivals[r.id] = need
        longest = max(longest, need)
        paths[r.id] = []
    total = steps if steps is not None else longest + 2
    for r in scenario.robots:
        (sx, sy), (dx, dy) = r.source, r.destination
        dist = math.hypot(dx - sx, dy - sy) or 1.0
        for k in range(total):
            stop = min(k, out.get(r.id, k))
            s = min(1.0, stop * r.max_velocity * step_s / dist)
            paths[r.id].append((sx + s * (dx - sx), sy + s * (dy - sy)))
    (folder / "logs").mkdir(parents=True, exist_ok=True)
    master, mm = [], []
    master.append(_line("state", time=WALL0, state="starting", why=None))
    master.append(_line("state", time=WALL0 + 1, state="running", why=None))
    ids = scenario.robot_ids
    if len(ids) > 1:
        master.append(_line("link_watch", src=ids[0], dst=ids[1]))
    for k in range(total):
        t = k * step_s
        arrived = sum(1 for r in ids if arrivals[r] <= k and r not in out)
        step = {"overrun": k == 3, "late": 0, "changed_pairs": 0, "arrived": arrived,
                "live": 1 + len(ids) - sum(1 for r in out.values() if r <= k),
                "wall": WALL0 + 2 + t, "ms": {"spaces": 1.0, "shape": 1.0}}
        if len(ids) > 1:  # the watched pair's ΔQ, as the engine logs it (made up: in range or not)
            near = math.dist(paths[ids[0]][k], paths[ids[1]][k]) < 18.0
            step["link"] = {"loss": 0.0 if near else 1.0, "delay_ms": 2.5 if near else 0.0,
                            "jitter_ms": 0.5 if near else 0.0,
                            "bandwidth_bps": 5e6 if near else 0, "linked": near}
        master.append(_line("step", time=WALL0 + 2 + t, step=k, t=t, **step))
        if k == pause_after:
            master.append(_line("state", time=WALL0 + 2 + t, state="paused", why=None))
            master.append(_line("state", time=WALL0 + 2 + t, state="running", why=None))
        for r in ids:
            if arrivals[r] == k and r not in out:
                mm.append(_line("arrival", step=k, t=t, robot=r, position=list(paths[r][k])))
            if out.get(r) == k:
                mm.append(_line("robot_out", step=k, t=t, robot=r, position=list(paths[r][k])))
        mm.append(_line("step", step=k, t=t, present=len(ids), reports=len(ids), late=[]))
    master.append(_line("finished", why="every robot arrived", step=total - 1))
    master.append(_line("state", state="stopped", why="every robot arrived"))
    for r in scenario.robots:
        lines = [_line("settings", id=r.id, radius=r.radius, priority=r.priority,
                       source=list(r.source), destination=list(r.destination),
                       max_velocity=r.max_velocity)]
        for k in range(total):
            if r.id in out and k > out[r.id]:
                break
            state = ("planning" if k == 0 else "arrived" if arrivals[r.id] <= k else "moving")
            lines.append(_line("step", step=k, t=k * step_s, position=list(paths[r.id][k]),
                               velocity=[0.0, 0.0], state=state, neighbours=0))
        (logs / r.id).mkdir(parents=True, exist_ok=True)
        (logs / r.id / f"{r.id}.jsonl").write_text("".join(lines))
    (logs / "map_manager").mkdir(parents=True, exist_ok=True)
    (logs / "map_manager" / "map_manager.jsonl").write_text("".join(mm))
    (logs / "master.jsonl").write_text("".join(master))
    (folder / "scenario.json").write_text(json.dumps(scenario.to_json()))
    (folder / "run.json").write_text(json.dumps({
        "experiment": experiment, "scenario": scenario.name, "mode": "fast", "state": "stopped",
        "why": "every robot arrived", "map_manager": "map_manager", "robots": len(ids)}))
    return folder


class Decoded:
    """The world as the page builds it from frames (``view.js``'s ``World``), in Python."""

    def __init__(self, scene: dict) -> None:
        self.ids = [r["id"] for r in scene["robots"]]
        self.n = len(self.ids)
        self.xy: list[tuple[float, float] | None] = [None] * self.n
        self.st = ["w"] * self.n
        self.links: dict[int, int] = {}
        self.ob: list[float] = []
        self.info: dict = {}
        self.step = -1
        self.t = 0.0
        self.ended = False

    def apply(self, f: dict) -> None:
        self.info.update(f.get("info") or {})
        if f["f"] == "info":
            return
        if f["f"] == "end":
            self.ended = True
            return
        if f["f"] == "full":
            xy = f["xy"]
            self.xy = [None if xy[2 * i] is None else (xy[2 * i] / 100, xy[2 * i + 1] / 100)
                       for i in range(self.n)]
            self.st = list(f["st"])
            self.links = {p: int(q) for q, ps in f["ln"].items() for p in ps}
            self.ob = [v / 100 for v in f["ob"]]
        else:
            mv = f.get("mv", [])
            for k in range(0, len(mv), 3):
                self.xy[mv[k]] = None if mv[k + 1] is None else (mv[k + 1] / 100, mv[k + 2] / 100)
            st = f.get("st", [])
            for k in range(0, len(st), 2):
                self.st[st[k]] = st[k + 1]
            ob = f.get("ob", [])
            for k in range(0, len(ob), 3):
                self.ob[2 * ob[k]], self.ob[2 * ob[k] + 1] = ob[k + 1] / 100, ob[k + 2] / 100
            for q, ps in (f.get("la") or {}).items():
                for p in ps:
                    self.links[p] = int(q)
            for p in f.get("lr", []):
                del self.links[p]
        self.step, self.t = f["k"], f["t"]

    def link(self, a: str, b: str) -> float | None:
        """The loss drawn between two robots (None: no link)."""
        i, j = sorted((self.ids.index(a), self.ids.index(b)))
        q = self.links.get(i * self.n + j)
        return None if q is None else q / LOSS_LEVELS

    def robot(self, rid: str) -> tuple[tuple[float, float] | None, str]:
        i = self.ids.index(rid)
        return self.xy[i], self.st[i]


def write_long_run(folder: Path, steps: int, experiment: str = "elong0001",
                   chunk: int = 20_000) -> Path:
    """A results folder of a long run of scenario 2's pair (:data:`PAIR`), written fast: its
    two robots drive to and fro between their sources and destinations (so they meet, and
    their link comes and goes, every 900 steps), the master's step lines carry the watched
    pair's ΔQ, every 1,000th step overran, the Map Manager logs a collision every 10,000
    steps. About 150 + 2 × 110 + 80 bytes a step."""
    scenario = scenario_of(PAIR)
    a = scenario.robots[0]  # rb02 mirrors it through the origin
    logs = folder / "logs" / experiment
    for space in ("rb01", "rb02", "map_manager"):
        (logs / space).mkdir(parents=True, exist_ok=True)
    files = {"master": (logs / "master.jsonl").open("w"),
             "rb01": (logs / "rb01" / "rb01.jsonl").open("w"),
             "rb02": (logs / "rb02" / "rb02.jsonl").open("w"),
             "mm": (logs / "map_manager" / "map_manager.jsonl").open("w")}
    files["master"].write('{"event":"state","state":"running","why":null}\n'
                          '{"event":"link_watch","src":"rb01","dst":"rb02"}\n')
    (sx, sy), (dx, dy) = a.source, a.destination
    for start in range(0, steps, chunk):
        out: dict[str, list[str]] = {name: [] for name in files}
        for k in range(start, min(start + chunk, steps)):
            t, wall = k * 0.25, WALL0 + k * 0.25
            s = abs((k % 900) - 450) / 450  # 1 at the ends, 0 in the middle of the way
            s = 1.0 - s  # a at its source at k = 0 … its destination at k = 450
            ax, ay = sx + s * (dx - sx), sy + s * (dy - sy)
            near = abs(s - 0.5) < 0.15
            out["master"].append(
                f'{{"event":"step","time":{wall:.6f},"step":{k},"t":{t:.2f},'
                f'"overrun":{"true" if k % 1000 == 999 else "false"},"late":0,"arrived":0,'
                f'"live":3,"wall":{wall:.6f},"link":{{"loss":{0.0 if near else 1.0},'
                f'"delay_ms":2.5,"jitter_ms":0.5,"bandwidth_bps":5000000,'
                f'"linked":{"true" if near else "false"}}}}}\n')
            for name, (x, y) in (("rb01", (ax, ay)), ("rb02", (-ax, -ay))):
                out[name].append(
                    f'{{"event":"step","time":{wall:.6f},"step":{k},"t":{t:.2f},'
                    f'"position":[{x:.4f},{y:.4f}],"velocity":[0.5,0.0],"state":"moving",'
                    f'"neighbours":{int(near)}}}\n')
            out["mm"].append(f'{{"event":"step","time":{wall:.6f},"step":{k},"t":{t:.2f},'
                             f'"present":2,"reports":2,"late":[]}}\n')
            if k % 10_000 == 5_000:
                out["mm"].append(f'{{"event":"collision","step":{k},"t":{t:.2f},'
                                 f'"a":"rb01","b":"rb02"}}\n')
        for name, f in files.items():
            f.write("".join(out[name]))
    files["master"].write('{"event":"state","state":"stopped","why":"time limit"}\n')
    for f in files.values():
        f.close()
    (folder / "scenario.json").write_text(json.dumps(scenario.to_json()))
    (folder / "run.json").write_text(json.dumps({
        "experiment": experiment, "scenario": scenario.name, "mode": "fast",
        "state": "stopped", "why": "time limit", "map_manager": "map_manager", "robots": 2}))
    return folder
