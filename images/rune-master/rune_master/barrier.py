"""The step barrier, master side: barrier k is passed when every live space has arrived.

RUNE's time synchronisation, in one asyncio object with no I/O of its own (the WebSocket
endpoint feeds it, the step engine drives it):

* a space calls :meth:`StepBarrier.arrive` with step k and its report, and waits for the
  release of k (or a Stop);
* the engine calls :meth:`gather` for k: it returns the reports once every live space arrived,
  or at the timeout, when each missing space is declared failed and the run goes on without it;
* the engine calls :meth:`release` for k with the emulated time t_k.

A space that disconnects is failed at once; one that arrives after being failed is told to stop.
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from runespace.protocol import Release, Report, Stop


@dataclass(frozen=True)
class Released:
    everyone: Release | Stop
    special: dict[str, Release]

    def of(self, space: str) -> Release | Stop:
        return self.special.get(space, self.everyone)


@dataclass(frozen=True)
class Gathered:
    step: int
    reports: dict[str, Report | None]
    failed_now: dict[str, str]  # spaces declared failed while gathering this step, with why


class StepBarrier:
    def __init__(self, spaces: Iterable[str]) -> None:
        self.live: set[str] = set(spaces)
        self.failed: dict[str, str] = {}
        self._arrivals: dict[int, dict[str, Report | None]] = {}
        self._releases: dict[int, asyncio.Future[Released]] = {}
        self._changed = asyncio.Event()
        self._stopped: Stop | None = None

    # -- the spaces' side -------------------------------------------------------------------
    async def arrive(self, space: str, step: int, report: Report | None) -> Release | Stop:
        if self._stopped is not None:
            return self._stopped
        if space not in self.live:
            why = self.failed.get(space, "not a space of this experiment")
            return Stop(reason=f"space {space} is out of the run: {why}")
        self._arrivals.setdefault(step, {})[space] = report
        self._changed.set()
        released = await asyncio.shield(self._release_future(step))
        return released.of(space)

    def disconnect(self, space: str, why: str = "connection closed") -> None:
        if space in self.live:
            self.fail(space, why)

    # -- the engine's side ------------------------------------------------------------------
    async def gather(self, step: int, timeout_s: float) -> Gathered:
        """Wait until every live space arrived at ``step``; fail those missing at the timeout."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        failed_before = set(self.failed)
        while not self.live <= self._arrivals.get(step, {}).keys():
            remaining = deadline - loop.time()
            if remaining <= 0:
                for space in self.live - self._arrivals.get(step, {}).keys():
                    self.fail(space, f"missed barrier {step} (timeout {timeout_s:g} s)")
                break
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), remaining)
            except TimeoutError:
                continue
        arrived = self._arrivals.pop(step, {})
        reports = {s: r for s, r in arrived.items() if s in self.live}
        failed_now = {s: w for s, w in self.failed.items() if s not in failed_before}
        return Gathered(step, reports, failed_now)

    def release(self, step: int, t: float, step_s: float,
                special: Mapping[str, Release] | None = None) -> None:
        """Release barrier ``step``; ``special`` gives some spaces a message of their own."""
        everyone = Release(step=step, t=t, step_s=step_s)
        self._release_future(step).set_result(Released(everyone, dict(special or {})))
        self._releases.pop(step, None)

    def fail(self, space: str, why: str) -> None:
        self.live.discard(space)
        self.failed[space] = why
        self._changed.set()

    def stop(self, reason: str) -> None:
        """End the run: every waiting and every future arrival gets a Stop."""
        self._stopped = Stop(reason=reason)
        for future in self._releases.values():
            if not future.done():
                future.set_result(Released(self._stopped, {}))
        self._releases.clear()

    def _release_future(self, step: int) -> asyncio.Future[Released]:
        future = self._releases.get(step)
        if future is None:
            future = asyncio.get_running_loop().create_future()
            self._releases[step] = future
        return future
