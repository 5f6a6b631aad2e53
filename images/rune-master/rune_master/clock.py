"""The step clock: when barrier k may be released, and whether step k overran.

Real time: barrier k is released at wall time t0 + k·Δ (plus time spent paused), so emulated
and wall time advance together; a step whose arrivals and ΔQ push end after that instant is an
overrun and is released at once (the schedule stays anchored: later steps catch up).
As fast as possible: released as soon as everyone arrived. The wall clock and the sleep are
injected, so tests can drive it without waiting.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable

REALTIME = "realtime"
FAST = "fast"
MODES = (REALTIME, FAST)


class StepClock:
    def __init__(self, step_s: float, mode: str,
                 now: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], Awaitable[None]] = asyncio.sleep) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; known: {', '.join(MODES)}")
        self.step_s = step_s
        self.mode = mode
        self._now = now
        self._sleep = sleep
        self._t0: float | None = None
        self._paused_at: float | None = None
        self._paused_total = 0.0
        self.overruns = 0

    def start(self) -> None:
        self._t0 = self._now()

    def emulated(self, step: int) -> float:
        """t_k: the emulated time at the start of step k."""
        return step * self.step_s

    def pause(self) -> None:
        if self._paused_at is None:
            self._paused_at = self._now()

    def resume(self) -> None:
        if self._paused_at is not None:
            self._paused_total += self._now() - self._paused_at
            self._paused_at = None

    async def wait_release(self, step: int) -> bool:
        """Wait until barrier ``step`` may be released; True if the step overran."""
        if self.mode == FAST:
            return False
        if self._t0 is None:
            raise RuntimeError("StepClock.start() was not called")
        due = self._t0 + self._paused_total + step * self.step_s
        late = self._now() - due
        if late > 0:
            self.overruns += 1 if step > 0 else 0
            return step > 0
        await self._sleep(-late)
        return False

    def wall_elapsed(self) -> float:
        if self._t0 is None:
            return 0.0
        return self._now() - self._t0 - self._paused_total
