"""The step clock: when barrier k may be released, and whether step k overran.

Real time: barrier k is released at wall time t0 + k·Δ (plus time spent paused), so emulated
and wall time advance together. A step *overran* when its own work (from the release of k−1 to
every arrival at k and the ΔQ push) took longer than Δ. A barrier that is ready after its due
instant is released at once and counted *late*; the schedule stays anchored, so after one long
step the following ones are released early until the run has caught up (and are late, without
having overrun). As fast as possible: released as soon as everyone arrived. The wall clock and
the sleep are injected, so tests can drive it without waiting.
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
        self.overruns = 0  # steps whose own work took longer than Δ
        self.late = 0  # barriers released after their due instant
        self.max_lag_s = 0.0  # the furthest wall time fell behind the schedule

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

    async def wait_release(self, step: int, busy_s: float) -> bool:
        """Wait until barrier ``step`` may be released; True if step ``step − 1`` overran.

        ``busy_s``: how long step ``step − 1`` took, from its release to now.
        """
        if self.mode == FAST:
            return False
        if self._t0 is None:
            raise RuntimeError("StepClock.start() was not called")
        overran = step > 0 and busy_s > self.step_s
        self.overruns += overran
        due = self._t0 + self._paused_total + step * self.step_s
        lag = self._now() - due
        if lag > 0:
            self.late += step > 0
            self.max_lag_s = max(self.max_lag_s, lag)
            return overran
        await self._sleep(-lag)
        return overran

    def wall_elapsed(self) -> float:
        if self._t0 is None:
            return 0.0
        return self._now() - self._t0 - self._paused_total
