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

A long run is not read whole. Start-up (:class:`Replay`) reads ``run.json`` and
``scenario.json``, then the master's log once (every line validated; kept: the byte offset of
every :data:`BLOCK`-th step, the steps that overran, and its few other events) and the Map
Manager's once (only its arrival, robot-out and collision lines are parsed), and no robot's
log. The frames are made a window at a time (:func:`window_size` frames, 0.2–0.4 s of CPU up to
135 robots) when the page asks for one: the window's master lines are read again from
the nearest kept offset, each robot's lines are found by bisecting its log by step (a space
writes its steps in order), and the WLAN model runs over the window's steps only, from the
step before it (positions from :data:`TRAIL_STEPS` steps before, for the trails). Each step's
shadowing is drawn from the run's seed and the step's number, the same draw whichever window
makes it; ARF's rate state starts anew at the step before each window (a new connection
converges at once). The last :data:`CACHE_WINDOWS` windows are kept. Every line read is
validated (:mod:`.records`); a bad one met only when its window is made is a
:class:`~.folder.FolderError` naming its file and line, which the server answers with status
500 and that JSON.

A window's first frame is a full one (with the trails, the run's ``info`` and the watched
pair's ΔQ at that step), then one delta per step, as the live view sends them; the page keeps
a few windows and seeks within them.
"""

from __future__ import annotations

import bisect
import json
import re
import threading
from array import array
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar, overload

import numpy as np

from rune_master.step.deltaq import DeltaQTable, wlan_model
from rune_master.view.folder import Folder, FolderError, JsonLines
from rune_master.view.frames import (
    ARRIVED,
    FAILED,
    NO_POS,
    ROBOT_STATES,
    WAITING,
    LinkOrder,
    Scene,
    Snapshot,
    cm,
    delta_frame,
    full_frame,
    rtf,
)
from rune_master.view.live import RTF_STEPS, TRAIL_STEPS
from rune_master.view.records import (
    MASTER_EVENT,
    MASTER_STEP,
    ROBOT_STEP,
    RUN_FILE,
    SCENARIO_FILE,
    WORLD_EVENT,
    Arrival,
    Collision,
    FaultEvent,
    FaultLink,
    LinkWatch,
    MasterStep,
    RobotOut,
    RobotStep,
    RunFile,
    SpaceFailed,
    StateEvent,
)
from runespace.scenario import Scenario

T = TypeVar("T")

#: The master's log keeps the byte offset of every BLOCK-th step.
BLOCK = 64
#: Windows of frames kept made.
CACHE_WINDOWS = 8
#: A bisection of a robot's log reads the last this many bytes straight through.
SCAN_BYTES = 4096
#: The Map Manager's lines the replay uses, found by their event's name before they are parsed.
WORLD_WORDS = re.compile(rb"arrival|robot_out|collision")


def window_size(robots: int) -> int:
    """Frames a window holds, between 32 and 512: 0.2–0.4 s of CPU on this project's 2-core
    machine up to 135 robots (the WLAN model and the frame cost about 0.6 ms a step plus 0.5 µs
    a robot pair), more beyond (0.6 s at 200)."""
    return max(32, min(512, 640_000 // (1200 + robots * robots)))


@dataclass
class _Window:
    start: int
    frames: list[dict]  # as a page that applied every frame before sees them (delta at start)
    head: dict  # the window's first frame as a full one (what a page that seeks gets)
    encoded: bytes = b""


@dataclass(frozen=True)
class ReplayStep:
    """One step of the run as read back: its master record, where every robot was (metres, as
    its log has it), the snapshot the page draws, and the info beside it."""

    frame: int  # the frame it is (step index + 1)
    index: int  # the step's index in the master's log
    record: MasterStep
    position: np.ndarray  # (n, 2) metres: each robot's last logged position (its source first)
    snapshot: Snapshot
    info: dict
    _trail: tuple[np.ndarray, ...] = ()
    _n: int = 0

    def trails(self) -> list[np.ndarray]:
        return _trails(list(self._trail), self._n)


@dataclass
class _Master:
    """What start-up keeps of the master's log."""

    steps: int = 0
    blocks: array = field(default_factory=lambda: array("q"))  # offset of step i·BLOCK
    overruns: array = field(default_factory=lambda: array("q"))  # step indices that overran
    # the run's state from step index i on (the events before that step's line), in order
    state_at: list[int] = field(default_factory=list)
    states: list[str] = field(default_factory=list)
    final_state: str = "running"
    paused_after: set[int] = field(default_factory=set)  # paused before the next step
    # fault transitions for the info (by order) and for the ΔQ table (by step)
    fault_marks: list[tuple[int, str, str | None]] = field(default_factory=list)
    table_faults: list[tuple[int, str, FaultEvent]] = field(default_factory=list)
    failed: dict[str, int] = field(default_factory=dict)
    watch: LinkWatch | None = None
    last: MasterStep | None = None


class Replay:
    """A results folder's scene, its frames a window at a time, and the run's facts."""

    def __init__(self, folder: Path, links: bool = True, window: int | None = None) -> None:
        self.folder = Path(folder)
        self.dir = Folder(self.folder)
        self.run = _required(self.dir, lambda: self.dir.json(RUN_FILE, "run.json"), "run.json")
        self.experiment = self.run.experiment
        self.scenario = self._scenario(self.run)
        self.scene = Scene.of(self.scenario)
        try:  # sizes and places fit JSON (the records bound them; an extent could still not)
            json.dumps(self.scene.to_json("replay"), allow_nan=False)
        except ValueError:
            raise FolderError(self.dir.name("scenario.json"), "the scene's extent is not a "
                              "finite number") from None
        ids = list(self.scene.robots)
        logs = ("logs", self.experiment)
        if not self.dir.is_dir(*logs):
            raise FolderError(self.dir.name(*logs), f"missing (run.json names experiment "
                              f"{self.experiment!r})")
        master = _required(self.dir, lambda: JsonLines(self.dir, *logs, "master.jsonl"),
                           *logs, "master.jsonl")
        try:
            self.master = _scan_master(master, set(ids))
        finally:
            master.close()
        self.master_parts = (*logs, "master.jsonl")
        others = [d for d in self.dir.dirs(*logs) if d not in self.scene.index]
        mm = self.run.map_manager or (others[0] if others else "map_manager")
        self.arrival, self.out, self.collisions = _scan_world(self.dir, logs, mm, set(ids))
        for space, k in self.master.failed.items():
            self.out[space] = min(k, self.out.get(space, k))
        self.robot_logs = {r: self.dir.find(f"{r}.jsonl", *logs, r) for r in ids}
        self.window = window or window_size(len(ids))
        self.table = DeltaQTable(wlan_model(self.scenario, ids), ids, {r: ids for r in ids},
                                 np.random.default_rng(self.scenario.seed)) \
            if links and ids else None
        self._links = LinkOrder(self.scene)
        self._lock = threading.Lock()
        self._cache: OrderedDict[int, _Window] = OrderedDict()
        self.frames = Frames(self)

    def _scenario(self, run: RunFile) -> Scenario:
        try:
            doc = self.dir.json(SCENARIO_FILE, "scenario.json")
        except FileNotFoundError:
            was = f" (run.json's scenario_file {run.scenario_file!r} is not read: rune view " \
                  "reads only inside the folder)" if run.scenario_file else ""
            raise FolderError(self.dir.name("scenario.json"), "missing" + was) from None
        ids = [r.id for r in doc.robots]
        if len(set(ids)) < len(ids):
            twice = sorted({r for r in ids if ids.count(r) > 1})
            raise FolderError(self.dir.name("scenario.json"), f"robots: {twice[0]!r} twice")
        try:  # the domain's own checks: a radio standard or adapter QOMET does not know
            scenario = Scenario.from_json(doc.model_dump())
            wlan_model(scenario, ids or ["one"])
        except ValueError as e:
            raise FolderError(self.dir.name("scenario.json"), str(e)) from None
        return scenario

    # -- what the page asks -------------------------------------------------------------------
    @property
    def steps(self) -> int:
        return self.master.steps

    @property
    def windows(self) -> int:
        return (self.steps + 1 + self.window - 1) // self.window

    def scene_json(self) -> dict:
        watch = self.master.watch
        return self.scene.to_json("replay", experiment=self.experiment, steps=self.steps,
                                  state=self.run.state, why=self.run.why,
                                  folder=str(self.folder), window=self.window,
                                  watch_pair=[watch.src, watch.dst] if watch else None)

    def status(self) -> dict:
        """The experiment as ``GET /v1/experiments`` lists it (the fields the list page
        shows)."""
        last = self.master.last
        return {"id": self.experiment, "state": self.run.state, "why": self.run.why,
                "step": last.step if last else -1, "emulated_s": last.t if last else 0.0,
                "mode": self.run.mode, "results": str(self.folder),
                "robots_arrived": (last.arrived or 0) if last else 0,
                "scenario": self.scene.name, "replay": True}

    def window_json(self, w: int) -> bytes:
        """Window ``w``'s frames for the page: a full frame, then the deltas. A number that is
        not finite cannot get this far (the records refuse them); should one, it is an error,
        never a bare ``NaN`` the page cannot parse."""
        win = self._window(w)
        if not win.encoded:
            body = {"window": w, "start": win.start, "frames": [win.head, *win.frames[1:]]}
            try:
                win.encoded = json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
            except ValueError as e:
                raise FolderError(self.dir.name(*self.master_parts),
                                  f"window {w}: {e}") from None
        return win.encoded

    def _window(self, w: int) -> _Window:
        if not 0 <= w < self.windows:
            raise IndexError(f"no window {w}: the run has {self.windows} "
                             f"(0 to {self.windows - 1})")
        with self._lock:
            if w in self._cache:
                self._cache.move_to_end(w)
                return self._cache[w]
            win = self._make(w)
            self._cache[w] = win
            while len(self._cache) > CACHE_WINDOWS:
                self._cache.popitem(last=False)
            return win

    # -- one window ---------------------------------------------------------------------------
    def _make(self, w: int) -> _Window:
        a = w * self.window
        b = min(a + self.window, self.steps + 1)  # frames a … b-1; frame p is step index p-1
        frames: list[dict] = []
        head: dict = {}
        if a == 0:
            head = full_frame(self.scene.initial())
            if self.master.watch is not None:
                head["watch_pair"] = [self.master.watch.src, self.master.watch.dst]
            frames.append(head)
        info_prev: dict = {}
        prev = self.scene.initial()
        for s in self._walk(a, b):
            if s.frame >= a:
                frame = delta_frame(prev, s.snapshot)
                changed = {key: v for key, v in s.info.items() if info_prev.get(key) != v}
                if changed:
                    frame["info"] = changed
                if s.record.link is not None:
                    frame["watch"] = s.record.link.model_dump(exclude_none=True)
                frames.append(frame)
                if s.frame == a:
                    head = full_frame(s.snapshot, [_flat(t) for t in s.trails()])
                    head["info"] = s.info
                    if "watch" in frame:
                        head["watch"] = frame["watch"]
            prev, info_prev = s.snapshot, s.info
        return _Window(a, frames, head)

    def each_step(self) -> Iterator[ReplayStep]:
        """Every step of the run in order, as the frames have it (made a window at a time:
        the same links, states and positions as ``rune view``'s), for the exporters."""
        for w in range(self.windows):
            a = w * self.window
            for s in self._walk(a, min(a + self.window, self.steps + 1)):
                if s.frame >= a:
                    yield s

    def _walk(self, a: int, b: int) -> Iterator[ReplayStep]:
        """The steps of frames ``a - 1`` … ``b - 1`` (the one before the window is the first
        delta's reference; frame 0 is before any step and is not one)."""
        scene, ids = self.scene, list(self.scene.robots)
        lead = max(1, a - TRAIL_STEPS)  # the first frame made: trails, ARF and RTF before a
        recs = list(self._master_steps(lead - 1, b - 2))
        if not recs:
            return
        initial = scene.initial()
        ks = [r.step for r in recs]
        lines = {r: self._robot_steps(r, ks[0], ks[-1]) for r in ids}
        at = dict.fromkeys(ids, 0)
        pos = np.array(scene.source, dtype=float).reshape(-1, 2)
        logged = np.full(scene.n, WAITING, dtype=np.uint8)
        for r, (carry, _) in lines.items():
            if carry is not None:
                self._take(r, carry, pos, logged)
        faults = _Faults(self.master.table_faults, ks[0])
        table = self.table
        if table is not None:
            table.model.reset()
            table.fault_overrides.clear()
            for fid, event in faults.applied:
                self._lay(table, fid, event)
        leave = self.scenario.on_arrival == "leave"
        trail: deque[np.ndarray] = deque([initial.xy] if lead == 1 else [], TRAIL_STEPS)
        in_force = _InForce(self.master.fault_marks)
        snap = initial
        for j, rec in enumerate(recs):
            p, k = lead + j, rec.step
            for r in ids:
                steps, i = lines[r][1], at[r]
                while i < len(steps) and steps[i].step <= k:
                    self._take(r, steps[i], pos, logged)
                    i += 1
                at[r] = i
            xy = cm(pos)
            trail.append(xy)
            if p < a - 1:  # only its position is needed (a trail of the window's first frame)
                continue
            gone = {r for r, s in self.out.items() if s <= k}
            state = logged.copy()
            for r in ids:
                if r in gone:
                    state[scene.index[r]] = FAILED
                elif self.arrival.get(r, k + 1) <= k:
                    state[scene.index[r]] = ARRIVED
            level = snap.links
            if table is not None:
                # as the Map Manager reports them: a robot that arrived and left is not there
                present = {r: (float(pos[scene.index[r], 0]), float(pos[scene.index[r], 1]))
                           for r in ids if not (leave and self.arrival.get(r, k + 1) < k)}
                for fid, event in faults.due(k):  # before the step's ΔQ, as the engine's hook
                    if not self._lay(table, fid, event):
                        table.clear_fault(fid)
                # the run's own step, with the step's shadowing drawn from (seed, k): the same
                # draws whichever window computes it
                matrix = table.step(present, {}, sorted(gone),
                                    np.random.default_rng([self.scenario.seed, k]))
                level = self._links.levels(matrix, present)
            snap = Snapshot(step=k, t=rec.t, xy=xy, state=state, links=level,
                            obstacles=scene.obstacle_xy(rec.t),
                            rtf=_rtf(recs[max(0, j - RTF_STEPS):j + 1]))
            yield ReplayStep(frame=p, index=lead - 1 + j, record=rec, position=pos.copy(),
                             snapshot=snap, info=self._info(lead - 1 + j, rec,
                                                            in_force.at(lead - 1 + j)),
                             _trail=tuple(trail), _n=scene.n)

    def _take(self, robot: str, line: RobotStep, pos: np.ndarray, logged: np.ndarray) -> None:
        """A robot's step line: where it is, and its state as drawn (waiting when its log
        names one the view does not draw)."""
        i = self.scene.index[robot]
        if line.position is not None:
            pos[i] = line.position[:2]
        logged[i] = ROBOT_STATES.get(line.state or "", WAITING)

    def _info(self, i: int, rec: MasterStep, faults: list[str]) -> dict:
        """What the page shows beside the world at step index ``i``."""
        m = self.master
        at = bisect.bisect_right(m.state_at, i) - 1
        current = m.states[at] if at >= 0 else "running"
        # how the run ended (stopping, stopped, failed) shows with the last step
        state = m.final_state if i == m.steps - 1 else current
        return {"late": rec.late, "overruns": bisect.bisect_right(m.overruns, i),
                "live": rec.live, "arrived": rec.arrived,
                "collisions": int(np.searchsorted(self.collisions, rec.step, side="right")),
                "state": state, "paused": current == "paused" or i in m.paused_after,
                "faults": faults}

    def _lay(self, table: DeltaQTable, fid: str, event: FaultEvent) -> bool:
        """Lay an applied fault on the table (True), or say it ends (False)."""
        if event.outcome != "applied":
            return False
        pairs = fault_pairs(event, list(self.scene.robots))
        if pairs:
            table.set_fault(fid, pairs)
        return True

    def _master_steps(self, first: int, last: int) -> Iterator[MasterStep]:
        """The master's step lines of step indices ``first`` … ``last``."""
        if last < first:
            return
        log = JsonLines(self.dir, *self.master_parts)
        try:
            block = first // BLOCK
            i = block * BLOCK
            for offset, line, end in log.lines(self.master.blocks[block]):
                rec = log.parse(MASTER_STEP, offset, line, end)
                if rec is None:
                    continue
                if i >= first:
                    yield rec
                i += 1
                if i > last:
                    return
        finally:
            log.close()

    def _robot_steps(self, robot: str, k0: int, k1: int
                     ) -> tuple[RobotStep | None, list[RobotStep]]:
        """A robot's last step line before step ``k0`` (None: none), and its lines of steps
        ``k0`` … ``k1``, in order."""
        parts = self.robot_logs[robot]
        if parts is None:
            return None, []
        log = JsonLines(self.dir, *parts)
        carry, out, last = None, [], -1
        try:
            for offset, line, end in log.lines(_bisect(log, k0)):
                rec = log.parse(ROBOT_STEP, offset, line, end)
                if rec is None:
                    continue
                if rec.step < last:
                    raise log.error(offset, f"step {rec.step} after step {last}: a space "
                                    "logs its steps in order")
                last = rec.step
                if rec.step > k1:
                    break
                if rec.step < k0:
                    carry = rec
                else:
                    out.append(rec)
        finally:
            log.close()
        return carry, out


class _InForce:
    """The faults in force at each step index, by the master's order of events (for the info
    beside the world)."""

    def __init__(self, marks: list[tuple[int, str, str | None]]) -> None:
        self._marks, self._next = marks, 0
        self._now: dict[str, str] = {}

    def at(self, i: int) -> list[str]:
        """Step indices asked in increasing order."""
        while self._next < len(self._marks) and self._marks[self._next][0] <= i:
            _, fid, text = self._marks[self._next]
            self._next += 1
            if text is None:
                self._now.pop(fid, None)
            else:
                self._now[fid] = text
        return list(self._now.values())


class _Faults:
    """The fault transitions of the ΔQ table, by step: those before a window laid on at once,
    then each at its step."""

    def __init__(self, transitions: list[tuple[int, str, FaultEvent]], k: int) -> None:
        self._all = transitions
        self._next = bisect.bisect_left([s for s, _, _ in transitions], k)
        in_force: dict[str, FaultEvent] = {}
        for _, fid, event in transitions[:self._next]:
            if event.outcome == "applied":
                in_force[fid] = event
            else:
                in_force.pop(fid, None)
        self.applied = list(in_force.items())

    def due(self, k: int) -> Iterator[tuple[str, FaultEvent]]:
        while self._next < len(self._all) and self._all[self._next][0] <= k:
            _, fid, event = self._all[self._next]
            self._next += 1
            yield fid, event


def _required(folder: Folder, read: Callable[[], T], *parts: str) -> T:
    """``read()``, a missing file an error naming it."""
    try:
        return read()
    except FileNotFoundError:
        raise FolderError(folder.name(*parts), "missing") from None


def _bisect(log: JsonLines, k: int) -> int:
    """Where to read a space's log from to meet its last step line before step ``k`` first:
    bisects the file by byte (its steps are in order); a line out of order is met when read."""
    lo, hi = 0, log.size
    while hi - lo > SCAN_BYTES:
        mid = log.line_start((lo + hi) // 2)
        if mid >= hi:
            break
        first = None
        for offset, line, end in log.lines(mid):
            if offset >= hi:
                break
            try:
                rec = log.parse(ROBOT_STEP, offset, line, end)
            except FolderError:
                continue  # no guide; it is an error where a window reads it, not here
            if rec is not None:
                first = (offset, rec.step)
                break
        if first is None or first[1] >= k:
            hi = mid
        else:
            lo = first[0]
    return lo


def _rtf(recs: Sequence[MasterStep]) -> float | None:
    value = rtf([(r.t, r.wall) for r in recs if r.wall is not None])
    return value if value is None or np.isfinite(value) else None


def _trails(xys: list[np.ndarray], n: int) -> list[np.ndarray]:
    """Each robot's positions over ``xys`` (oldest first), the unknown ones left out."""
    stack = np.stack(xys, axis=1) if xys else np.zeros((n, 0, 2), np.int32)  # (n, steps, 2)
    return [pts[(pts != NO_POS).all(axis=1)] for pts in stack]


def _flat(points: np.ndarray) -> list[int]:
    return points.reshape(-1).tolist()


class Frames(Sequence[dict]):
    """Every frame of the run, as a page that applied each one before sees it (frame 0 a full
    one, then a delta per step), made a window at a time: for tests and tools, not the page."""

    def __init__(self, replay: Replay) -> None:
        self.replay = replay

    def __len__(self) -> int:
        return self.replay.steps + 1

    @overload
    def __getitem__(self, p: int) -> dict: ...

    @overload
    def __getitem__(self, p: slice) -> list[dict]: ...

    def __getitem__(self, p: int | slice) -> dict | list[dict]:
        if isinstance(p, slice):
            return [self[q] for q in range(*p.indices(len(self)))]
        if p < 0:
            p += len(self)
        if not 0 <= p < len(self):
            raise IndexError(p)
        w = self.replay.window
        return self.replay._window(p // w).frames[p % w]

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Sequence) and list(self) == list(other)

    __hash__ = None  # type: ignore[assignment]


CUT = {"loss": 1.0, "bandwidth_bps": 0.0}  # what a partition or an isolation sets


def fault_pairs(event: FaultEvent, robots: list[str]) -> dict[tuple[str, str], dict[str, float]]:
    """The ordered robot pairs a journal line's fault holds, with the ΔQ fields it forces (as
    ``rune_master.step.faults`` lays them on the ΔQ table)."""
    kind, known = event.kind, set(robots)
    if kind == "isolate":
        targets = [t for t in event.targets or [] if t in known]
        return {pair: CUT for a in targets for b in robots if a != b
                for pair in ((a, b), (b, a))}
    if kind == "partition":
        side = {r: g for g, group in enumerate(event.groups or []) for r in group
                if r in known}
        return {(a, b): CUT for a in side for b in side if side[a] != side[b]}
    link: FaultLink | None = event.link
    if kind == "link" and link is not None and link.src in known and link.dst in known:
        fields = {k: float(v) for k in ("loss", "delay_ms", "jitter_ms", "bandwidth_bps")
                  if (v := getattr(link, k)) is not None}
        pairs = [(link.src, link.dst)]
        if link.both:
            pairs.append((link.dst, link.src))
        return {pair: fields for pair in pairs} if fields else {}
    return {}


# -- start-up -----------------------------------------------------------------------------------
def _scan_master(log: JsonLines, robots: set[str]) -> _Master:
    """One pass over the master's log: every line validated, what the windows need kept."""
    m = _Master()
    state = "running"
    last_k = -1
    for offset, line, end in log.lines():
        rec = log.parse(MASTER_STEP, offset, line, end)
        if rec is not None:
            if rec.step <= last_k:
                raise log.error(offset, f"step {rec.step} after step {last_k}: the master's "
                                "steps increase")
            if m.steps % BLOCK == 0:
                m.blocks.append(offset)
            if rec.overrun:
                m.overruns.append(m.steps)
            m.steps += 1
            last_k, m.last = rec.step, rec
            continue
        event = log.parse(MASTER_EVENT, offset, line, end)
        if isinstance(event, StateEvent):
            state = event.state or state
            m.state_at.append(m.steps)
            m.states.append(state)
            if m.steps and state == "paused":
                m.paused_after.add(m.steps - 1)
        elif isinstance(event, FaultEvent):
            fid = str(event.fault)
            if event.outcome == "applied":
                targets = ", ".join(event.targets or [])
                text: str | None = f"{fid}: {event.description or ''}" + (
                    f" ({targets})" if targets else "")
            elif event.outcome in ("healed", "failed", "skipped"):
                text = None
            else:
                continue
            m.fault_marks.append((m.steps, fid, text))
            if event.step is not None:
                m.table_faults.append((event.step, fid, event))
        elif isinstance(event, SpaceFailed):
            if event.space in robots and event.step is not None:
                m.failed.setdefault(event.space, event.step)
        elif isinstance(event, LinkWatch) and m.watch is None:
            m.watch = event
    m.final_state = state
    m.table_faults.sort(key=lambda f: f[0])  # stable: the log's order within a step
    return m


def _scan_world(folder: Folder, logs: tuple[str, ...], space: str, robots: set[str]
                ) -> tuple[dict[str, int], dict[str, int], np.ndarray]:
    """The Map Manager's arrivals and robots out (robot → first step) and collisions (their
    steps, sorted); a run without its log has none."""
    arrival: dict[str, int] = {}
    out: dict[str, int] = {}
    collisions = array("q")
    parts = folder.find(f"{space}.jsonl", *logs, space)
    if parts is None:
        return arrival, out, np.zeros(0, np.int64)
    log = JsonLines(folder, *parts)
    try:
        for offset, line, end in log.matching(WORLD_WORDS):  # the others are not read
            event = log.parse(WORLD_EVENT, offset, line, end)
            if isinstance(event, Arrival) and event.robot in robots:
                arrival.setdefault(event.robot, event.step)
            elif isinstance(event, RobotOut) and event.robot in robots:
                out.setdefault(event.robot, event.step)
            elif isinstance(event, Collision):
                collisions.append(event.step)
    finally:
        log.close()
    return arrival, out, np.sort(np.frombuffer(collisions, dtype=np.int64))
