"""The step barrier, master side: barrier k is passed when every live space has arrived.

RUNE's time synchronisation, in one object with no I/O of its own (the space endpoint feeds it,
the step engine drives it):

* a space arrives at step k with its report (:meth:`StepBarrier.arrive_nowait`, given a callback
  for the reply, or :meth:`StepBarrier.arrive`, which awaits it);
* the engine calls :meth:`gather` for k: it returns the reports once every live space arrived,
  or at the timeout, when each missing space is declared failed and the run goes on without it;
* the engine calls :meth:`release` for k with the emulated time t_k: every waiting space gets
  its reply at once, encoded once for all of them.

A space that disconnects (or is refused, speaking another protocol version) is failed at once;
one that arrives after being failed is told to stop. Every failure is announced once, in the
next gather's ``failed_now``, whenever it happened (a failure between two gathers too), unless
whoever failed it announces it itself (a fault's kill).
Replies are callbacks rather than a future per space because a round with 100+ spaces must cost
the master well under a millisecond of bookkeeping (``make bench-barrier``).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

from runespace.protocol import Release, Report, Stop


@dataclass(frozen=True, slots=True)
class Frame:
    """A message to a space with its wire text, encoded once however many spaces get it."""

    message: Release | Stop
    data: bytes  # the message's JSON, UTF-8

    @classmethod
    def of(cls, message: Release | Stop) -> Frame:
        return cls(message, message.to_json())

    @property
    def stop(self) -> bool:
        return isinstance(self.message, Stop)


#: How a waiting space is answered; called once, from the event loop.
Reply = Callable[[Frame], None]


@dataclass(frozen=True)
class Gathered:
    step: int
    reports: dict[str, Report | None]
    failed_now: dict[str, str]  # spaces failed since the last gather returned, with why


class StepBarrier:
    def __init__(self, spaces: Iterable[str]) -> None:
        self.live: set[str] = set(spaces)
        self.failed: dict[str, str] = {}
        self._unannounced: dict[str, str] = {}  # failed, not yet in a gather's failed_now
        self._arrivals: dict[int, dict[str, Report | None]] = {}
        self._waiting: dict[int, dict[str, Reply]] = {}
        self._changed = asyncio.Event()
        self._gathering: int | None = None  # the step gather() waits for
        self._stopped: Frame | None = None
        self._stopped_spaces: dict[str, Frame] = {}  # told to stop before the others
        self._interrupted = False

    # -- the spaces' side -------------------------------------------------------------------
    def arrive_nowait(self, space: str, step: int, report: Report | None, reply: Reply) -> None:
        """Record ``space`` at barrier ``step``; ``reply`` gets the release (or a Stop)."""
        if self._stopped is not None or space in self._stopped_spaces:
            reply(self._stopped or self._stopped_spaces[space])
            return
        if space not in self.live:
            why = self.failed.get(space, "not a space of this experiment")
            reply(Frame.of(Stop(reason=f"space {space} is out of the run: {why}")))
            return
        arrived = self._arrivals.setdefault(step, {})
        arrived[space] = report
        self._waiting.setdefault(step, {})[space] = reply
        if self._gathering == step and len(arrived) >= len(self.live) \
                and self.live <= arrived.keys():
            self._changed.set()  # wake the engine once, when the last one is in

    async def arrive(self, space: str, step: int, report: Report | None) -> Release | Stop:
        """:meth:`arrive_nowait` for a space that lives in the master's own event loop."""
        replied: asyncio.Future[Frame] = asyncio.get_running_loop().create_future()
        self.arrive_nowait(space, step, report,
                           lambda frame: replied.done() or replied.set_result(frame))
        return (await replied).message

    def disconnect(self, space: str, why: str = "connection closed") -> None:
        if space in self.live:
            self.fail(space, why)

    # -- the engine's side ------------------------------------------------------------------
    async def gather(self, step: int, timeout_s: float) -> Gathered:
        """Wait until every live space arrived at ``step``; fail those missing at the timeout."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        self._gathering = step
        while not self.live <= self._arrivals.get(step, {}).keys():
            if self._interrupted:  # the run is ending: nobody is failed for being late
                break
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
        self._gathering = None
        arrived = self._arrivals.pop(step, {})
        reports = {s: r for s, r in arrived.items() if s in self.live}
        failed_now, self._unannounced = self._unannounced, {}
        return Gathered(step, reports, failed_now)

    def release(self, step: int, t: float, step_s: float,
                special: Mapping[str, Release] | None = None) -> None:
        """Release barrier ``step``; ``special`` gives some spaces a message of their own."""
        everyone = Frame.of(Release(step=step, t=t, step_s=step_s))
        special = special or {}
        for space, reply in self._waiting.pop(step, {}).items():
            reply(Frame.of(special[space]) if space in special else everyone)

    def interrupt(self) -> None:
        """End the current (and any later) gather now, with whoever has arrived."""
        self._interrupted = True
        self._changed.set()

    def fail(self, space: str, why: str, *, announced: bool = False) -> None:
        """``space`` is out of the run; ``announced``: the caller has published it."""
        self.live.discard(space)
        self.failed[space] = why
        if not announced:
            self._unannounced[space] = why
        self._changed.set()

    def stop_space(self, space: str, reason: str) -> bool:
        """End the run for one space: its Stop now if it waits, else at its next arrival;
        True if it was waiting (it is on its way out)."""
        frame = self._stopped_spaces.setdefault(space, Frame.of(Stop(reason=reason)))
        for replies in self._waiting.values():
            reply = replies.pop(space, None)
            if reply is not None:
                reply(frame)
                return True
        return False

    def waiting(self, space: str) -> bool:
        """Whether ``space`` waits at a barrier for its release."""
        return any(space in replies for replies in self._waiting.values())

    def stop(self, reason: str) -> None:
        """End the run: every waiting and every future arrival gets a Stop."""
        self._stopped = Frame.of(Stop(reason=reason))
        waiting, self._waiting = self._waiting, {}
        for replies in waiting.values():
            for reply in replies.values():
                reply(self._stopped)
