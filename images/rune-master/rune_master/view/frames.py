"""The view's frames: one step of the world as the page draws it, and what changed since the last.

A run's :class:`Scene` (robots, obstacles, the field, the visual range) is sent once. Each step
is a :class:`Snapshot`, quantised so that what does not visibly change is not sent:

* positions in whole centimetres (``int32``; :data:`NO_POS` where a robot was never seen);
* each robot's state, one of :data:`STATES`: ``m`` moving, ``w`` waiting, ``a`` arrived,
  ``f`` failed (out of the run);
* the WLAN links: an unordered pair is linked when either direction is, and carries the worse
  direction's loss (a one-way link has 100 % the other way) in :data:`LOSS_LEVELS` levels:
  level q is a loss of q / 20, within ±2.5 %;
* the moving obstacles' centres, in centimetres;
* each robot's planned trajectory, when the source has it: its waypoints ``[t, x, y]`` in
  centiseconds and centimetres (the Map Manager has them; its report does not carry them yet,
  see :mod:`.live`). Without one the page draws the straight way to the destination.

The page gets a full frame first (:func:`full_frame`), then one delta frame per step
(:func:`delta_frame`): only the robots whose centimetres changed, the states that changed, the
links added or whose level changed, the links gone. Keys a frame does not need are left out::

    full:  {"f": "full", "k": step, "t": s, "rtf": x, "xy": [x0, y0, x1, y1, …],
            "st": "mmwaf…", "ob": [x, y, …], "ln": {"q": [p, …], …}, "tr": [[x, y, …], …],
            "pl": {"i": [t, x, y, …], …}}
    delta: {"f": "d", "k": step, "t": s, "rtf": x, "mv": [i, x, y, …], "st": [i, "a", …],
            "ob": [j, x, y, …], "la": {"q": [p, …], …}, "lr": [p, …], "pl": {"i": […], …}}

``i`` indexes the scene's robots, ``j`` in ``ob`` its moving obstacles; a link is its pair's
number ``p = i·n + j`` (i < j, n robots), grouped by loss level ``q`` (links at the edge of
range come and go every step with the shadowing draw: grouped, each costs about 5 bytes); ``x``,
``y`` are centimetres (``null``: unknown), ``tr`` is each robot's trail (its last positions,
oldest first), ``pl`` the plans that changed (``[]``: none now), ``rtf`` the real-time factor
over the last steps. A stream may add ``info`` (overruns, late steps, paused, faults in
force…); :func:`encode` makes the bytes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from channel.deltaq import DeltaQMatrix
from runespace.motion import ObstacleMotion
from runespace.scenario import Box, Circle, Scenario

#: The robots' states, one character each, in code order.
STATES = "mwaf"
MOVING, WAITING, ARRIVED, FAILED = range(4)
#: Loss is sent as an integer level 0 … LOSS_LEVELS (level q: loss q / LOSS_LEVELS).
LOSS_LEVELS = 20
#: A position never known (sent as ``null``).
NO_POS = np.iinfo(np.int32).min
#: Below this speed (m/s) a robot is waiting rather than moving.
MOVING_EPS = 0.01
#: A robot's own log names more states than the view draws.
ROBOT_STATES = {"moving": MOVING, "planning": MOVING, "waiting": WAITING, "idle": WAITING,
                "arrived": ARRIVED, "failed": FAILED}
#: Margin round everything in the scene, metres.
MARGIN_M = 2.0


def cm(xy: np.ndarray) -> np.ndarray:
    """Metres to whole centimetres (NaN: :data:`NO_POS`)."""
    a = np.asarray(xy, dtype=float)
    out = np.full(a.shape, NO_POS, dtype=np.int32)
    ok = np.isfinite(a)
    out[ok] = np.rint(a[ok] * 100.0).astype(np.int32)
    return out


def loss_levels(loss: np.ndarray) -> np.ndarray:
    return np.rint(np.clip(loss, 0.0, 1.0) * LOSS_LEVELS).astype(np.int8)


@dataclass(frozen=True)
class Scene:
    """What does not change during a run: sent once, before any frame."""

    name: str
    step_s: float
    robots: tuple[str, ...]
    radius: tuple[float, ...]
    priority: tuple[int, ...]
    source: tuple[tuple[float, float], ...]
    destination: tuple[tuple[float, float], ...]
    obstacles: tuple[dict, ...]
    moving: tuple[ObstacleMotion, ...]  # the moving obstacles, in scene order
    visual_range: float
    bounds: tuple[float, float, float, float]  # x_min, y_min, x_max, y_max (metres)
    index: dict[str, int] = field(default_factory=dict)

    @classmethod
    def of(cls, scenario: Scenario) -> Scene:
        obstacles, moving, extent = [], [], []
        for r in scenario.robots:
            for x, y in (r.source, r.destination):
                extent += [(x - r.radius, y - r.radius), (x + r.radius, y + r.radius)]
        for o in scenario.obstacles:
            x, y = o.position
            d: dict = {"id": o.id, "kind": o.shape.kind, "x": x, "y": y, "moving": None}
            if isinstance(o.shape, Circle):
                d["radius"] = o.shape.radius
            elif isinstance(o.shape, Box):
                d.update(width=o.shape.width, height=o.shape.height,
                         angle_deg=o.shape.angle_deg)
            else:
                d["points"] = [list(p) for p in o.shape.points]
                extent += list(o.shape.points)
            r = o.radius
            points = [o.position, *(o.motion.waypoints if o.motion else ())]
            extent += [(px + s * r, py + s * r) for px, py in points for s in (-1, 1)]
            if o.motion is not None:
                d["moving"] = len(moving)
                moving.append(ObstacleMotion.of(o))
            obstacles.append(d)
        e = np.asarray(extent, dtype=float).reshape(-1, 2) if extent else np.zeros((1, 2))
        lo, hi = e.min(axis=0) - MARGIN_M, e.max(axis=0) + MARGIN_M
        ids = scenario.robot_ids
        return cls(name=scenario.name, step_s=scenario.step_s, robots=ids,
                   radius=tuple(r.radius for r in scenario.robots),
                   priority=tuple(r.priority for r in scenario.robots),
                   source=tuple(r.source for r in scenario.robots),
                   destination=tuple(r.destination for r in scenario.robots),
                   obstacles=tuple(obstacles), moving=tuple(moving),
                   visual_range=scenario.sensors.visual_range,
                   bounds=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
                   index={r: i for i, r in enumerate(ids)})

    @property
    def n(self) -> int:
        return len(self.robots)

    def obstacle_xy(self, t: float) -> np.ndarray:
        """The moving obstacles' centres at emulated time ``t`` (cm, one row each)."""
        if not self.moving:
            return np.zeros((0, 2), dtype=np.int32)
        return cm(np.array([m.position_at(t) for m in self.moving]))

    def to_json(self, mode: str, **extra: object) -> dict:
        return {"name": self.name, "mode": mode, "step_s": self.step_s,
                "robots": [{"id": r, "radius": rad, "priority": p, "source": list(s),
                            "destination": list(d)}
                           for r, rad, p, s, d in zip(self.robots, self.radius, self.priority,
                                                      self.source, self.destination,
                                                      strict=True)],
                "obstacles": list(self.obstacles), "visual_range": self.visual_range,
                "bounds": list(self.bounds), "states": STATES, "loss_levels": LOSS_LEVELS,
                **extra}

    def initial(self) -> Snapshot:
        """Before the first step: every robot waiting at its source, no links."""
        return Snapshot(step=-1, t=0.0, xy=cm(np.array(self.source, dtype=float).reshape(-1, 2)),
                        state=np.full(self.n, WAITING, dtype=np.uint8),
                        links=no_links(self.n), obstacles=self.obstacle_xy(0.0))


def no_links(n: int) -> np.ndarray:
    return np.full((n, n), -1, dtype=np.int8)


@dataclass(frozen=True)
class Snapshot:
    """One step as drawn (quantised): see the module's docstring."""

    step: int
    t: float
    xy: np.ndarray  # (n, 2) int32 cm
    state: np.ndarray  # (n,) uint8, index into STATES
    links: np.ndarray  # (n, n) int8: level of pair i < j at [i, j]; -1 no link (and below)
    obstacles: np.ndarray  # (m, 2) int32 cm
    rtf: float | None = None
    #: robot index → its planned trajectory, flat [t cs, x cm, y cm, …] (robots with one)
    plans: dict[int, tuple[int, ...]] = field(default_factory=dict)


def plans_of(scene: Scene, plans: Mapping[str, Sequence[Sequence[float]]] | None,
             previous: dict[int, tuple[int, ...]]) -> dict[int, tuple[int, ...]]:
    """The robots' plans: the previous ones, with those ``plans`` (robot → [[t, x, y], …],
    the ones that changed) replaced; an empty list ends a robot's plan."""
    if not plans:
        return previous
    out = dict(previous)
    for r, waypoints in plans.items():
        i = scene.index.get(r)
        if i is None:
            continue
        if not len(waypoints):
            out.pop(i, None)
            continue
        w = np.asarray(waypoints, dtype=float).reshape(-1, 3)
        out[i] = tuple(np.rint(w * 100.0).astype(np.int64).reshape(-1).tolist())
    return out


class LinkOrder:
    """Reads a ΔQ matrix's links in the scene's robot order (the matrix's may differ).

    It reads the matrix's linked pairs (``DeltaQMatrix.link_flats``), not its n² flags: a
    step costs what its links do, plus one fill of the (n, n) levels."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self._nodes: tuple[str, ...] | None = None
        self._scene_of: np.ndarray | None = None  # matrix index → scene index (-1: not there)

    def levels(self, matrix: DeltaQMatrix, present: Collection[str] | None = None) -> np.ndarray:
        """(n, n) link levels of the scene's robots (upper triangle; -1 no link); with
        ``present``, a robot not in it (it arrived and left the field) has no link drawn (the
        model parks every such robot at one far point, where they "reach" each other)."""
        n = self.scene.n
        if matrix.nodes != self._nodes:
            at = self.scene.index
            self._scene_of = np.array([at.get(r, -1) for r in matrix.nodes], dtype=np.int64)
            self._nodes = matrix.nodes
        scene_of = self._scene_of
        assert scene_of is not None
        flats = matrix.link_flats()
        m = len(matrix.nodes)
        i, j = scene_of[flats // m], scene_of[flats % m]
        loss = matrix.loss.reshape(-1)[flats]
        keep = (i >= 0) & (j >= 0) & (i != j)
        if present is not None and len(present) < n:
            here = np.array([r in present for r in self.scene.robots])
            keep &= here[np.maximum(i, 0)] & here[np.maximum(j, 0)]
        i, j, loss = i[keep], j[keep], loss[keep]
        # an unordered pair is linked when either direction is, at the worse one's loss (a
        # direction without a link counts as loss 1)
        pair = np.minimum(i, j) * n + np.maximum(i, j)
        pairs, which, count = np.unique(pair, return_inverse=True, return_counts=True)
        worst = np.full(pairs.size, -np.inf)
        np.maximum.at(worst, which, loss)
        worst[count < 2] = 1.0
        out = no_links(n)
        out.reshape(-1)[pairs] = loss_levels(worst)
        return out


def states_of(scene: Scene, velocities: Mapping[str, tuple[float, float]],
              arrived: Collection[str], out: Collection[str],
              previous: np.ndarray) -> np.ndarray:
    """Each robot's state from the Map Manager's report: failed (out of the run), arrived,
    moving (faster than :data:`MOVING_EPS`), else waiting; a robot the report leaves out
    (it left the field) keeps its previous state unless it arrived or failed."""
    state = previous.copy()
    arrived, out = set(arrived), set(out)
    for i, r in enumerate(scene.robots):
        if r in out:
            state[i] = FAILED
        elif r in arrived:
            state[i] = ARRIVED
        elif r in velocities:
            vx, vy = velocities[r]
            state[i] = MOVING if math.hypot(vx, vy) > MOVING_EPS else WAITING
    return state


def positions_of(scene: Scene, positions: Mapping[str, tuple[float, float]],
                 previous: np.ndarray) -> np.ndarray:
    """The robots' centimetres; one the report leaves out keeps its last position."""
    xy = previous.copy()
    known = [(i, p) for r, p in positions.items() if (i := scene.index.get(r)) is not None]
    if known:
        at = np.fromiter((i for i, _ in known), dtype=np.int64, count=len(known))
        xy[at] = cm(np.array([p for _, p in known], dtype=float).reshape(-1, 2))
    return xy


# -- frames ---------------------------------------------------------------------------------
def _flat_xy(xy: np.ndarray) -> list[int | None]:
    out: list[int | None] = xy.reshape(-1).tolist()
    return [None if v == NO_POS else v for v in out]


def _time(t: float) -> float:
    return round(t, 3)


def _by_level(links: np.ndarray, where: np.ndarray) -> dict[str, list[int]]:
    """The pairs ``where`` is True, as pair numbers grouped by their level in ``links``."""
    flat = np.flatnonzero(where)
    levels = links.reshape(-1)[flat]
    return {str(q): flat[levels == q].tolist() for q in np.unique(levels).tolist()}


def full_frame(s: Snapshot, trails: Sequence[Sequence[int | None]] | None = None) -> dict:
    """Everything of one step (what a page that just connected, or fell behind, gets)."""
    frame: dict = {"f": "full", "k": s.step, "t": _time(s.t), "rtf": s.rtf,
                   "xy": _flat_xy(s.xy), "st": "".join(STATES[c] for c in s.state.tolist()),
                   "ob": _flat_xy(s.obstacles), "ln": _by_level(s.links, s.links >= 0)}
    if s.plans:
        frame["pl"] = {str(i): list(p) for i, p in sorted(s.plans.items())}
    if trails is not None:
        frame["tr"] = [list(t) for t in trails]
    return frame


def delta_frame(prev: Snapshot, cur: Snapshot) -> dict:
    """What changed from ``prev`` to ``cur``, quantised (see the module's docstring)."""
    frame: dict = {"f": "d", "k": cur.step, "t": _time(cur.t), "rtf": cur.rtf}
    moved = np.flatnonzero((cur.xy != prev.xy).any(axis=1))
    if len(moved):
        rows = np.column_stack([moved, cur.xy[moved]]).reshape(-1).tolist()
        if (cur.xy[moved] == NO_POS).any():
            rows = [None if v == NO_POS else v for v in rows]
        frame["mv"] = rows
    changed = np.nonzero(cur.state != prev.state)[0]
    if len(changed):
        frame["st"] = [v for i in changed.tolist() for v in (i, STATES[cur.state[i]])]
    if len(cur.obstacles):
        shifted = np.nonzero((cur.obstacles != prev.obstacles).any(axis=1))[0]
        if len(shifted):
            frame["ob"] = [v for j in shifted.tolist() for v in (j, *cur.obstacles[j].tolist())]
    diff = cur.links != prev.links
    if diff.any():
        added = _by_level(cur.links, diff & (cur.links >= 0))
        if added:
            frame["la"] = added
        removed = np.flatnonzero(diff & (cur.links < 0))
        if len(removed):
            frame["lr"] = removed.tolist()
    if cur.plans is not prev.plans:
        changed = {str(i): list(cur.plans.get(i, ()))
                   for i in sorted(cur.plans.keys() | prev.plans.keys())
                   if cur.plans.get(i) != prev.plans.get(i)}
        if changed:
            frame["pl"] = changed
    return frame


def encode(frame: dict) -> bytes:
    """A frame's compact JSON (no spaces), UTF-8."""
    return json.dumps(frame, separators=(",", ":")).encode()


def rtf(times: Sequence[tuple[float, float]]) -> float | None:
    """Real-time factor over (emulated, wall) pairs, oldest first: emulated over wall time."""
    if len(times) < 2:
        return None
    (t0, w0), (t1, w1) = times[0], times[-1]
    return round((t1 - t0) / (w1 - w0), 2) if w1 > w0 else None
