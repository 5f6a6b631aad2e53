"""The step engine: RUNE's lock-step, one experiment at a time.

One step k, in this order (docs/design.md, "One step"):

1. gather barrier k: every live space has arrived; the Map Manager's report holds the
   ground-truth positions at t_k (a space that misses the timeout is failed, the run goes on;
   so is a robot the Map Manager names as breaking the protocol, ``WorldReport.faulty``);
   then the hook (the faults due at k), and the robots out of the run are silenced;
2. ΔQ: the link table runs the QOMET model once for all ordered pairs;
3. shape: every robot's row goes to the shaper, which touches only the pairs that changed;
4. wait for the release instant (real time: t0 + k·Δ; fast: now), holding here while paused;
5. release barrier k with t_k, and the connected pairs for the Map Manager.

The engine knows nothing of HTTP or Docker: the barrier, clock, link table and the shaper's
``apply`` are handed to it, and what happens is published as plain dict events. Each step
event also carries the ΔQ of one watched pair (by default the first two robots), so the results
can draw a link's quality over emulated time without logging n² numbers a step.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from channel.deltaq import DeltaQMatrix
from rune_master.step.barrier import StepBarrier
from rune_master.step.clock import StepClock
from rune_master.step.deltaq import DeltaQTable
from runespace.protocol import Release, WorldReport

ShapeStep = Callable[[DeltaQMatrix], Awaitable[int]]  # apply this step's ΔQ: pairs changed
Publish = Callable[[dict], None]


class StepHook(Protocol):
    """What happens between gathering barrier k and its ΔQ (the faults due at step k)."""

    async def at_step(self, step: int) -> None: ...


#: Once a step, after its release: (k, t_k, the Map Manager's report, the ΔQ applied, the
#: robots out of the run); the live view's feed.
Observe = Callable[[int, float, WorldReport | None, DeltaQMatrix | None, Collection[str]], None]


@dataclass
class EngineStatus:
    step: int = -1
    emulated_s: float = 0.0
    overruns: int = 0
    arrived: list[str] = field(default_factory=list)
    collisions: int = 0
    changed_pairs: int = 0
    finished: str | None = None  # why the run ended, once it has
    failed: bool = False  # it ended because the world was lost (the Map Manager failed)
    #: the step a pause holds: gathered and shaped, its release waiting for resume (None
    #: while not held), so that a pause can be seen to have taken hold
    held: int | None = None


class StepEngine:
    def __init__(self, *, barrier: StepBarrier, clock: StepClock, deltaq: DeltaQTable,
                 shape: ShapeStep, map_manager: str, robots: Sequence[str],
                 barrier_timeout_s: float, first_barrier_timeout_s: float,
                 time_limit_s: float, publish: Publish,
                 watch: tuple[str, str] | None = None,
                 stop_spaces_at_end: bool = True, hook: StepHook | None = None,
                 observe: Observe | None = None, free: Collection[str] = (),
                 free_until_s: Mapping[str, float] | None = None) -> None:
        self.barrier = barrier
        self.clock = clock
        self.deltaq = deltaq
        self.shape = shape
        self.map_manager = map_manager
        self.robots = tuple(robots)
        #: the free-running robots among them: in no barrier, out of the run when their
        #: program exits (:meth:`free_exited`), which is no reason for the run to end
        self.free = frozenset(free)
        self.stepped = tuple(r for r in self.robots if r not in self.free)
        self.free_out: dict[str, str] = {}
        #: when each free-running robot on a fixed trajectory reaches its end (emulated s): a
        #: run whose stepped robots have all arrived goes on until the running ones have too
        self.free_until_s = dict(free_until_s or {})
        self.timeout_s = barrier_timeout_s
        # barrier 0 waits for every space to initialise (config, sockets): give it longer
        self.first_timeout_s = max(first_barrier_timeout_s, barrier_timeout_s)
        self.time_limit_s = time_limit_s
        self.publish = publish
        #: tell every space to stop when the run ends; an owner that stops them itself (one
        #: at a time, ``ExperimentRun``) leaves them waiting at the last barrier instead
        self.stop_spaces_at_end = stop_spaces_at_end
        self.watch = watch if watch is not None else (
            (self.robots[0], self.robots[1]) if len(self.robots) > 1 else None)
        self.hook = hook
        self.observe = observe
        self.status = EngineStatus()
        self._running = asyncio.Event()
        self._running.set()
        self._stop: str | None = None
        self._cpu0: float | None = None  # the master's CPU time when stepping began

    # -- control ----------------------------------------------------------------------------
    def pause(self) -> None:
        self._running.clear()
        self.clock.pause()

    def resume(self) -> None:
        self.clock.resume()
        self._running.set()

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    def request_stop(self, why: str) -> None:
        self._stop = why
        self._running.set()
        self.barrier.interrupt()  # a gather waiting out a long timeout ends now

    def free_exited(self, space: str, why: str) -> None:
        """A free-running space's program exited: out of the run from the next step (its
        radio off, its body where it stopped), as a failed robot is."""
        if space in self.free:
            self.free_out.setdefault(space, why)

    # -- the loop ---------------------------------------------------------------------------
    async def run(self) -> str:
        """Step until every robot arrived, the time limit, a stop request, or a lost world."""
        k = 0
        released_at = time.perf_counter()
        while True:
            gathered = await self.barrier.gather(k, self.timeout_s if k else self.first_timeout_s)
            gathered_at = time.perf_counter()
            if k == 0:
                self.clock.start()
                self._cpu0 = time.process_time()
                if self.watch:
                    self.publish({"event": "link_watch", "src": self.watch[0],
                                  "dst": self.watch[1]})
            world = gathered.reports.get(self.map_manager)
            failed_now = dict(gathered.failed_now)
            if world is not None:
                for robot, why in world.faulty.items():  # what the Map Manager found
                    if robot in self.robots and robot in self.barrier.live:
                        self.barrier.fail(robot, why, announced=True)
                        # told now, so that its own log says why it is out
                        self.barrier.stop_space(robot, f"out of the run: {why}")
                        failed_now[robot] = why
            for space, why in failed_now.items():
                self.publish({"event": "space_failed", "space": space, "why": why, "step": k})
            if self.hook is not None:
                await self.hook.at_step(k)
            why = self._finished(k, world)
            if why:
                return self._finish(why)
            out = sorted(r for r in self.robots
                         if r in self.barrier.failed or r in self.free_out)
            changed, matrix = await self._shape(world, out)
            shaped_at = time.perf_counter()
            if not self._running.is_set():
                self.status.held = k
                await self._running.wait()
                self.status.held = None
            if self._stop:
                return self._finish(self._stop)
            overrun = await self.clock.wait_release(k, shaped_at - released_at)
            t = self.clock.emulated(k)
            connected = matrix.connected_pairs() if matrix is not None else []
            special = {self.map_manager: Release(step=k, t=t, step_s=self.clock.step_s,
                                                 connected=connected, out=out)}
            self.barrier.release(k, t, self.clock.step_s, special)
            # where step k−1's wall time went: the spaces (release → last arrival), ΔQ + shaper
            took = {"spaces": _ms(gathered_at - released_at), "shape": _ms(shaped_at - gathered_at)}
            released_at = time.perf_counter()
            self._record(k, t, changed, overrun, world, took, matrix)
            k += 1

    def _finished(self, k: int, world: WorldReport | None) -> str | None:
        if self._stop:
            return self._stop
        if self.map_manager in self.barrier.failed:
            self.status.failed = True
            return f"the Map Manager failed: {self.barrier.failed[self.map_manager]}"
        # free-running robots never arrive: the stepped ones, or the time limit, end a run
        live = [r for r in self.stepped if r in self.barrier.live]
        moving = max((until for r, until in self.free_until_s.items()
                      if r not in self.free_out), default=0.0)
        if world is not None and self.stepped and set(live) <= set(world.arrived) \
                and self.clock.emulated(k) >= moving:
            out = len(self.stepped) - len(live)
            return "every robot arrived" if not out else \
                f"every live robot arrived ({out} out of the run)"
        if self.clock.emulated(k) > self.time_limit_s:
            return f"time limit of {self.time_limit_s:g} s reached"
        return None

    async def _shape(self, world: WorldReport | None,
                     out: Sequence[str]) -> tuple[int, DeltaQMatrix | None]:
        """The step's ΔQ (robots ``out`` of the run have no radio), into the shaper."""
        if world is None:
            self.deltaq.silence(out)
            return 0, None
        matrix = self.deltaq.step(world.positions, world.velocities, out)
        return await self.shape(matrix), matrix

    def _record(self, k: int, t: float, changed: int, overrun: bool,
                world: WorldReport | None, took: dict[str, float],
                matrix: DeltaQMatrix | None) -> None:
        s = self.status
        s.step, s.emulated_s, s.overruns, s.changed_pairs = k, t, self.clock.overruns, changed
        if world is not None:
            s.arrived, s.collisions = list(world.arrived), world.collisions
        event = {"event": "step", "step": k, "t": t, "overrun": overrun,
                 "late": self.clock.late, "changed_pairs": changed, "arrived": len(s.arrived),
                 "live": len(self.barrier.live), "wall": time.time(), "ms": took}
        if self.watch and matrix is not None:
            event["link"] = self._watched(matrix)
        self.publish(event)
        if self.observe is not None:
            self.observe(k, t, world, matrix, self.deltaq.silenced)

    def _watched(self, matrix: DeltaQMatrix) -> dict:
        """The watched pair's ΔQ as applied this step (overrides and CONDUITs included)."""
        dq = matrix.delta_q(*self.watch)
        return {"loss": round(dq.loss, 6), "delay_ms": round(dq.delay_ms, 4),
                "jitter_ms": round(dq.jitter_ms, 4), "bandwidth_bps": round(dq.bandwidth_bps),
                "linked": not dq.cut}

    def _finish(self, why: str) -> str:
        self.status.finished = why
        if self.stop_spaces_at_end:
            self.barrier.stop(why)
        cpu = None if self._cpu0 is None else round(time.process_time() - self._cpu0, 3)
        # the master's own CPU over the stepping (all its threads): what it costs per step
        self.publish({"event": "finished", "why": why, "step": self.status.step,
                      "master_cpu_s": cpu})
        return why


def _ms(seconds: float) -> float:
    return round(seconds * 1e3, 2)
