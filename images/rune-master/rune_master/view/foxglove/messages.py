"""A run as Foxglove's well-known messages: plain dicts, one function per message, no I/O.

Both the MCAP file (:mod:`.export`) and the live server (:mod:`.live`) write what these build,
on the same channels (:data:`CHANNELS`), so a run opens the same way from a file or live. Every
message is JSON (``message_encoding`` ``json``) under Foxglove's published JSON schema of the same
name (vendored in ``schemas/``), except the two of our own, ``rune.LinkDeltaQ`` and
``rune.StepTiming`` (``schemas/rune.*.json``).

The world is the ``world`` frame, metres, z up; emulated time t_k is every message's time
(:func:`stamp`). Per step:

* ``/scene`` (``foxglove.SceneUpdate``): each robot as a disc to scale (a flat cylinder)
  coloured by its state (:data:`STATE_COLOURS`) with its id above it; every obstacle to scale
  (a circle as a cylinder, a box as a cube turned by its angle, a polygon as its outline), the
  moving ones where they are at t_k; the WLAN links of connected pairs as one line list, each
  line coloured by its loss (green 0 % to red 100 %);
* ``/timing`` (``rune.StepTiming``): the step, whether it overran, how many so far, late
  releases, live spaces, robots arrived;
* ``/deltaq`` (``rune.LinkDeltaQ``): the watched pair's ΔQ as the master applied it.

And when they happen: ``/plans/<robot>`` (``foxglove.PosesInFrame``) a robot's planned
trajectory when it changed; ``/log`` (``foxglove.Log``) the spaces' and the master's log lines;
``/faults`` (``foxglove.Log``) each fault as it was applied and healed.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from functools import cache
from importlib import resources
from typing import Any

import numpy as np

from rune_master.view.frames import ARRIVED, FAILED, LOSS_LEVELS, MOVING, NO_POS, WAITING, Scene

FRAME = "world"
#: A robot's disc and an obstacle's height (metres): flat, so the top view reads as a map.
ROBOT_HEIGHT_M = 0.2
OBSTACLE_HEIGHT_M = 0.5
LINK_WIDTH_M = 0.05
LABEL_SIZE = 14.0  # pixels (scale-invariant text)

#: (r, g, b, a) of each state the view draws.
STATE_COLOURS = {MOVING: (0.16, 0.50, 0.73, 1.0), WAITING: (0.95, 0.61, 0.07, 1.0),
                 ARRIVED: (0.15, 0.68, 0.38, 1.0), FAILED: (0.75, 0.22, 0.17, 1.0)}
STATE_NAMES = {MOVING: "moving", WAITING: "waiting", ARRIVED: "arrived", FAILED: "failed"}
OBSTACLE_COLOUR = (0.45, 0.45, 0.45, 0.9)
WHITE = (1.0, 1.0, 1.0, 1.0)

#: Foxglove's log levels.
DEBUG, INFO, WARNING, ERROR = 1, 2, 3, 4

#: topic → schema name (a ``/plans/<robot>`` topic per robot is ``foxglove.PosesInFrame``).
CHANNELS = {"/scene": "foxglove.SceneUpdate", "/timing": "rune.StepTiming",
            "/deltaq": "rune.LinkDeltaQ", "/log": "foxglove.Log", "/faults": "foxglove.Log"}
PLANS = "/plans/"
PLAN_SCHEMA = "foxglove.PosesInFrame"


@cache
def schema(name: str) -> dict:
    """The JSON schema ``name`` (``foxglove.SceneUpdate``, ``rune.StepTiming``…), as vendored."""
    text = resources.files(__package__).joinpath("schemas", f"{name}.json").read_text("utf-8")
    return json.loads(text)


def topic_schema(topic: str) -> str:
    return PLAN_SCHEMA if topic.startswith(PLANS) else CHANNELS[topic]


def ns(t: float) -> int:
    """Emulated seconds as nanoseconds (a message's ``log_time``)."""
    return max(0, round(t * 1e9))


def stamp(t: float) -> dict:
    sec, nsec = divmod(ns(t), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


# -- geometry -------------------------------------------------------------------------------
def _vec(x: float, y: float, z: float = 0.0) -> dict:
    return {"x": float(x), "y": float(y), "z": float(z)}


def _yaw(angle: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(angle / 2), "w": math.cos(angle / 2)}


IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _pose(x: float, y: float, z: float = 0.0, angle: float = 0.0) -> dict:
    return {"position": _vec(x, y, z), "orientation": _yaw(angle) if angle else IDENTITY}


def _colour(c: Sequence[float]) -> dict:
    return {"r": c[0], "g": c[1], "b": c[2], "a": c[3]}


def loss_colour(loss: float) -> tuple[float, float, float, float]:
    """Green (no loss) through yellow to red (all lost)."""
    q = min(1.0, max(0.0, loss))
    return (min(1.0, 2 * q), min(1.0, 2 * (1 - q)), 0.0, 0.9)


def _entity(t: dict, eid: str, **primitives: list) -> dict:
    """A SceneEntity with every field the schema requires (a lifetime of 0: until replaced)."""
    meta = primitives.pop("metadata", [])
    out = {"timestamp": t, "frame_id": FRAME, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
           "frame_locked": False, "metadata": meta}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
                 "models"):
        out[kind] = primitives.get(kind, [])
    return out


def _cylinder(x: float, y: float, radius: float, height: float, colour: Sequence[float]) -> dict:
    return {"pose": _pose(x, y, height / 2), "size": _vec(2 * radius, 2 * radius, height),
            "bottom_scale": 1.0, "top_scale": 1.0, "color": _colour(colour)}


def _line(kind: int, points: list[dict], colour: Sequence[float],
          colours: list[dict] | None = None, width: float = LINK_WIDTH_M) -> dict:
    return {"type": kind, "pose": _pose(0.0, 0.0), "thickness": width,
            "scale_invariant": False, "points": points, "color": _colour(colour),
            "colors": colours or [], "indices": []}


LINE_STRIP, LINE_LOOP, LINE_LIST = 0, 1, 2


# -- per step -------------------------------------------------------------------------------
def scene_update(scene: Scene, t: float, xy: np.ndarray, state: np.ndarray,
                 links: np.ndarray) -> dict:
    """One step's ``foxglove.SceneUpdate``: robots at ``xy`` (metres, one row each; NaN: not
    known, not drawn) in ``state`` (:mod:`..frames`' codes), every obstacle where it is at
    ``t``, and the links (``links[i, j]``, i < j: the pair's loss level, -1 none)."""
    ts = stamp(t)
    entities = []
    for i, rid in enumerate(scene.robots):
        x, y = float(xy[i, 0]), float(xy[i, 1])
        if not (math.isfinite(x) and math.isfinite(y)):
            continue
        s = int(state[i])
        entities.append(_entity(
            ts, f"robot/{rid}",
            cylinders=[_cylinder(x, y, scene.radius[i], ROBOT_HEIGHT_M, STATE_COLOURS[s])],
            texts=[{"pose": _pose(x, y, ROBOT_HEIGHT_M + 0.3), "billboard": True,
                    "font_size": LABEL_SIZE, "scale_invariant": True, "color": _colour(WHITE),
                    "text": rid}],
            metadata=[{"key": "state", "value": STATE_NAMES[s]},
                      {"key": "priority", "value": str(scene.priority[i])}]))
    for o in scene.obstacles:
        entities.append(_obstacle(ts, o, scene, t))
    pairs = np.argwhere(links >= 0)
    points, colours = [], []
    for i, j in pairs.tolist():
        c = _colour(loss_colour(int(links[i, j]) / LOSS_LEVELS))
        for k in (i, j):
            points.append(_vec(xy[k, 0], xy[k, 1], ROBOT_HEIGHT_M))
            colours.append(c)
    entities.append(_entity(ts, "links", lines=[_line(LINE_LIST, points, (0, 1, 0, 0.9),
                                                      colours)] if points else []))
    return {"deletions": [], "entities": entities}


def _obstacle(ts: dict, o: Mapping[str, Any], scene: Scene, t: float) -> dict:
    x, y = o["x"], o["y"]
    dx = dy = 0.0
    if o.get("moving") is not None:
        nx, ny = scene.moving[o["moving"]].position_at(t)
        dx, dy = float(nx) - x, float(ny) - y
    eid, kind = f"obstacle/{o['id']}", o["kind"]
    h = OBSTACLE_HEIGHT_M
    meta = [{"key": "kind", "value": kind},
            {"key": "moving", "value": "yes" if o.get("moving") is not None else "no"}]
    if kind == "circle":
        return _entity(ts, eid, cylinders=[_cylinder(x + dx, y + dy, o["radius"], h,
                                                     OBSTACLE_COLOUR)], metadata=meta)
    if kind == "box":
        cube = {"pose": _pose(x + dx, y + dy, h / 2, math.radians(o["angle_deg"])),
                "size": _vec(o["width"], o["height"], h), "color": _colour(OBSTACLE_COLOUR)}
        return _entity(ts, eid, cubes=[cube], metadata=meta)
    outline = [_vec(px + dx, py + dy, h) for px, py in o["points"]]
    return _entity(ts, eid, lines=[_line(LINE_LOOP, outline, OBSTACLE_COLOUR, width=0.1)],
                   metadata=meta)


def positions_m(xy_cm: np.ndarray) -> np.ndarray:
    """A snapshot's centimetres as metres (NaN where never known)."""
    out = xy_cm.astype(float) / 100.0
    out[(xy_cm == NO_POS).any(axis=1)] = np.nan
    return out


def step_timing(t: float, step: int, overrun: bool, overruns: int, late: int,
                live: int | None, arrived: int | None) -> dict:
    return {"timestamp": stamp(t), "step": step, "t": t, "overrun": overrun,
            "overruns": overruns, "late": late, "live": live, "arrived": arrived}


def link_deltaq(t: float, step: int, src: str, dst: str, link: Mapping[str, Any]) -> dict:
    return {"timestamp": stamp(t), "step": step, "src": src, "dst": dst,
            "loss": float(link["loss"]), "delay_ms": float(link["delay_ms"]),
            "jitter_ms": float(link["jitter_ms"]),
            "bandwidth_bps": float(link["bandwidth_bps"]),
            "linked": bool(link["linked"]) if link.get("linked") is not None else True}


def plan(t: float, waypoints: Sequence[Sequence[float]]) -> dict:
    """A robot's planned trajectory (``[t, x, y]`` waypoints) as poses, each facing the next."""
    poses = []
    for a, w in enumerate(waypoints):
        nxt = waypoints[a + 1] if a + 1 < len(waypoints) else None
        prev = waypoints[a - 1] if a else None
        ref = (w, nxt) if nxt is not None else (prev, w) if prev is not None else None
        angle = math.atan2(ref[1][2] - ref[0][2], ref[1][1] - ref[0][1]) if ref else 0.0
        poses.append(_pose(w[1], w[2], ROBOT_HEIGHT_M, angle))
    return {"timestamp": stamp(t), "frame_id": FRAME, "poses": poses}


# -- logs -----------------------------------------------------------------------------------
#: A log line's event → its level (others are INFO).
LEVELS = {"collision": WARNING, "robot_out": WARNING, "space_failed": ERROR, "error": ERROR,
          "frame_missing": WARNING, "send_failed": WARNING, "dropped": WARNING,
          "logs_missing": ERROR, "teardown_incomplete": ERROR, "results_failed": ERROR}
#: Fields of a log line its message leaves out (they are the message's time, name and level).
NOT_SHOWN = ("event", "time", "traceback")


def log(t: float, name: str, event: Mapping[str, Any], file: str = "", line: int = 0) -> dict:
    """One log line (``{"event": …, …}``) as a ``foxglove.Log`` of the space ``name``."""
    kind = str(event.get("event", "?"))
    rest = {k: v for k, v in event.items() if k not in NOT_SHOWN}
    text = kind + (" " + json.dumps(rest, separators=(",", ":"), default=str) if rest else "")
    if "traceback" in event:
        text += "\n" + str(event["traceback"])
    return {"timestamp": stamp(t), "level": LEVELS.get(kind, INFO), "message": text,
            "name": name, "file": file, "line": max(0, line)}


def fault(t: float, event: Mapping[str, Any]) -> dict:
    """A fault's transition (applied, healed, failed, skipped) as a ``foxglove.Log``."""
    outcome = str(event.get("outcome", "?"))
    what = event.get("description") or event.get("kind") or ""
    targets = event.get("targets") or []
    text = f"fault {event.get('fault')} {outcome}" + (f": {what}" if what else "") + (
        f" ({', '.join(map(str, targets))})" if targets else "")
    level = WARNING if outcome == "applied" else ERROR if outcome == "failed" else INFO
    return {"timestamp": stamp(t), "level": level, "message": text, "name": "faults",
            "file": "", "line": 0}


def metadata(run: Mapping[str, Any]) -> dict[str, str]:
    """The run's facts for the file's ``run`` metadata record (strings only)."""
    keys = ("experiment", "scenario", "seed", "mode", "algorithm", "planner_setting", "state",
            "why", "started", "ended", "robots", "shaper_backend")
    out = {k: str(run[k]) for k in keys if run.get(k) is not None}
    for k, v in (run.get("versions") or {}).items():
        out[f"version.{k}"] = str(v)
    return out
