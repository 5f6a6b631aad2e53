"""The live view of one running experiment: fed each step by the step engine, read by the pages.

The master learns where every robot is from the Map Manager's report at each barrier, and the
links from that step's ΔQ snapshot; neither is kept anywhere else per step. So the engine hands
both to :meth:`LiveView.observe` once a step (on the event loop, after the release), which

* turns them into this step's :class:`~.frames.Snapshot` (cheap numpy; no JSON unless a page
  is watching),
* keeps each robot's trail (its last :data:`TRAIL_STEPS` positions) for pages that connect
  later, and the ΔQ of every linked pair over the last :data:`HISTORY_STEPS` steps (``float32``:
  24 bytes a link a step, 6 MB at 1,000 robots and their ~3,000 links) for the pair a user
  picks (a pair that was not linked at a step had no link there: loss 1, nothing else),
* encodes one delta frame for all watching pages and queues it to each. A page that falls more
  than :data:`QUEUE_FRAMES` behind is not queued more: its next frame is a full one (now), so a
  slow page skips steps instead of lagging ever further behind.

The planned trajectories are the Map Manager's (each robot reports its own when it changes);
its report carries the changed ones (``WorldReport.plans``: robot → ``[[t, x, y], …]``), and
the page draws them (a robot with none yet: the straight way to its destination).

How a run feeds it: ``ExperimentRun`` holds one (``self.view = LiveView(scenario)``), hands
``observe=self.view.observe`` to its ``StepEngine``, and the engine, once a step in ``_record``
(after the step event), calls ``self.observe(k, t, world, matrix, self.deltaq.silenced)``.
The routes find it as ``run.view`` (:func:`rune_master.control.view_routes.live_view`).
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Collection

import numpy as np

from channel.deltaq import DeltaQMatrix
from rune_master.view.frames import (
    NO_POS,
    LinkOrder,
    Scene,
    Snapshot,
    delta_frame,
    encode,
    full_frame,
    plans_of,
    positions_of,
    rtf,
    states_of,
)
from runespace.protocol import WorldReport
from runespace.scenario import Scenario

#: Positions kept per robot for its trail (10 s at 250 ms).
TRAIL_STEPS = 40
#: Steps of every pair's ΔQ kept for the pair panel (20 s at 250 ms).
HISTORY_STEPS = 80
_DQ_FIELDS = ("loss", "delay_ms", "jitter_ms", "bandwidth_bps")
_NO_LINK_ROW = np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32)
_NO_LINKS = (np.zeros(0, dtype=np.int64), np.zeros((0, len(_DQ_FIELDS)), dtype=np.float32))
#: Frames a page may be behind before it is sent a full frame instead.
QUEUE_FRAMES = 16
#: Steps the real-time factor is measured over.
RTF_STEPS = 8


class Subscription:
    """One page's stream: a full frame first (and after falling behind), then the deltas."""

    def __init__(self, view: LiveView) -> None:
        self.view = view
        self.frames: deque[bytes] = deque()
        self.resync = True
        self._ready = asyncio.Event()

    def push(self, frame: bytes) -> None:
        if self.resync:
            return  # the full frame it gets next is at least this recent
        if len(self.frames) >= QUEUE_FRAMES:
            self.frames.clear()
            self.resync = True
        else:
            self.frames.append(frame)
        self._ready.set()

    async def next(self, timeout_s: float) -> bytes | None:
        """The next frame to send, or None when no step came within ``timeout_s``."""
        if not self.resync and not self.frames:
            self._ready.clear()
            try:
                await asyncio.wait_for(self._ready.wait(), timeout_s)
            except TimeoutError:
                return None
        if self.resync:
            self.resync = False
            self.frames.clear()
            return encode(self.view.full())
        return self.frames.popleft() if self.frames else None

    def close(self) -> None:
        self.view.subscribers.discard(self)


class LiveView:
    def __init__(self, scenario: Scenario, trail_steps: int = TRAIL_STEPS,
                 history_steps: int = HISTORY_STEPS) -> None:
        self.scene = Scene.of(scenario)
        self.current: Snapshot = self.scene.initial()
        self.subscribers: set[Subscription] = set()
        self._links = LinkOrder(self.scene)
        n = self.scene.n
        self._trail = np.full((trail_steps, n, 2), NO_POS, dtype=np.int32)
        self._trail_len = 0
        self._trail_at = 0  # the ring's next slot
        self._times: deque[tuple[float, float]] = deque(maxlen=RTF_STEPS + 1)
        self._history_steps = history_steps
        #: per slot, the linked pairs' flat indices (ascending) and their ΔQ (float32)
        self._dq: list[tuple[np.ndarray, np.ndarray]] = [_NO_LINKS] * history_steps
        self._dq_nodes_of: tuple[str, ...] | None = None
        self._dq_nodes: dict[str, int] = {}
        self._dq_steps = np.full(history_steps, -1, dtype=np.int64)
        self._dq_at = 0
        #: how long observe took, last and most (ms): its cost in the step
        self.observe_ms = 0.0
        self.observe_ms_max = 0.0
        #: bytes of the last delta frame, and of all delta frames so far
        self.last_frame_bytes = 0
        self.frame_bytes = 0
        self.frames = 0

    # -- the engine's side --------------------------------------------------------------------
    def observe(self, step: int, t: float, world: WorldReport | None,
                matrix: DeltaQMatrix | None, out: Collection[str] = ()) -> None:
        """Step ``step`` at emulated ``t``: the Map Manager's report, the ΔQ applied, and the
        robots out of the run (failed or killed)."""
        started = time.perf_counter()
        prev = self.current
        scene = self.scene
        if world is not None:
            xy = positions_of(scene, world.positions, prev.xy)
            state = states_of(scene, world.velocities, world.arrived, out, prev.state)
            plans = plans_of(scene, world.plans, prev.plans)  # the plans that changed
        else:
            xy, state = prev.xy, states_of(scene, {}, (), out, prev.state)
            plans = prev.plans
        if matrix is not None:
            links = self._links.levels(matrix, world.positions if world is not None else None)
        else:
            links = prev.links
        self._times.append((t, time.monotonic()))
        cur = Snapshot(step=step, t=t, xy=xy, state=state, links=links,
                       obstacles=scene.obstacle_xy(t), rtf=rtf(self._times), plans=plans)
        self._trail[self._trail_at] = xy
        self._trail_at = (self._trail_at + 1) % len(self._trail)
        self._trail_len = min(self._trail_len + 1, len(self._trail))
        if matrix is not None:
            self._keep_dq(step, matrix)
        self.current = cur
        if self.subscribers:
            frame = encode(delta_frame(prev, cur))
            self.last_frame_bytes = len(frame)
            self.frame_bytes += len(frame)
            self.frames += 1
            for sub in list(self.subscribers):
                sub.push(frame)
        self.observe_ms = (time.perf_counter() - started) * 1e3
        self.observe_ms_max = max(self.observe_ms_max, self.observe_ms)

    def _keep_dq(self, step: int, matrix: DeltaQMatrix) -> None:
        """Keep the step's linked pairs and their ΔQ (float32) in the ring: what a pair that
        is not linked has is no link (loss 1, nothing else), what the shaper applies to it."""
        if matrix.nodes != self._dq_nodes_of:
            self._dq_nodes_of = matrix.nodes
            self._dq_nodes = {name: i for i, name in enumerate(matrix.nodes)}
            self._dq_steps[:] = -1
        flats = matrix.link_flats()
        values = np.column_stack([getattr(matrix, name).reshape(-1)[flats]
                                  for name in _DQ_FIELDS]).astype(np.float32)
        at = self._dq_at
        self._dq[at] = (flats, values)
        self._dq_steps[at] = step
        self._dq_at = (at + 1) % self._history_steps

    # -- the pages' side ----------------------------------------------------------------------
    def subscribe(self) -> Subscription:
        sub = Subscription(self)
        self.subscribers.add(sub)
        return sub

    def trails(self) -> list[list[int | None]]:
        """Each robot's last positions, oldest first (cm, flat x, y)."""
        k = self._trail_len
        order = [(self._trail_at - k + i) % len(self._trail) for i in range(k)]
        ring = self._trail[order] if k else np.zeros((0, self.scene.n, 2), np.int32)
        out = []
        for i in range(self.scene.n):
            pts = ring[:, i, :]
            pts = pts[(pts != NO_POS).all(axis=1)]
            out.append(pts.reshape(-1).tolist())
        return out

    def full(self) -> dict:
        return full_frame(self.current, self.trails())

    def pair(self, a: str, b: str) -> dict:
        """ΔQ both ways between robots ``a`` and ``b``: now and over the kept steps (oldest
        first). KeyError for a robot the run does not have."""
        for r in (a, b):
            if r not in self.scene.index:
                raise KeyError(f"no robot {r!r} in this experiment")
        out: dict = {"a": a, "b": b, "steps": [], "ab": None, "ba": None}
        if self._dq_nodes_of is None or a not in self._dq_nodes or b not in self._dq_nodes:
            return out
        order = [(self._dq_at + i) % self._history_steps for i in range(self._history_steps)]
        order = [i for i in order if self._dq_steps[i] >= 0]
        out["steps"] = self._dq_steps[order].tolist()
        n = len(self._dq_nodes)
        for key, (s, d) in (("ab", (a, b)), ("ba", (b, a))):
            flat = self._dq_nodes[s] * n + self._dq_nodes[d]
            rows = np.tile(_NO_LINK_ROW, (len(order), 1))
            linked = np.zeros(len(order), dtype=bool)
            for row, slot in enumerate(order):
                flats, values = self._dq[slot]
                k = int(np.searchsorted(flats, flat))
                if k < flats.size and flats[k] == flat:
                    rows[row], linked[row] = values[k], True
            series = {name: np.round(rows[:, c].astype(float), 4).tolist()
                      for c, name in enumerate(_DQ_FIELDS)}
            series["linked"] = linked.tolist()
            out[key] = series
        return out
