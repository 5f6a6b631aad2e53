"""Waiting in tests: on the event itself, or by polling real state, never on a fixed sleep.

A test that sleeps "long enough" passes on a quiet machine and fails on a busy one; one that
waits for what it needs passes on both, as fast as the machine allows, and when what it waits
for never comes, fails saying what it saw. ``what`` may be a callable, called only on failure,
so the message can print the state observed at the end. Test support, not product code.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import TypeVar

T = TypeVar("T")
What = str | Callable[[], str]


def _said(what: What) -> str:
    return what() if callable(what) else what


class _Deadline:
    """One poll's end: :meth:`met` says whether a value will do, and fails once time is up."""

    def __init__(self, timeout_s: float, what: What, now: Callable[[], float]) -> None:
        self.timeout_s, self.what, self.now = timeout_s, what, now
        self.at = now() + timeout_s

    def met(self, value: object) -> bool:
        if value:
            return True
        if self.now() >= self.at:
            raise AssertionError(f"timed out after {self.timeout_s:g} s waiting for "
                                 f"{_said(self.what)}")
        return False


def wait_for(predicate: Callable[[], T], timeout_s: float, what: What,
             interval_s: float = 0.1) -> T:
    """Poll ``predicate`` until it returns something truthy (returned); fail after
    ``timeout_s``."""
    deadline = _Deadline(timeout_s, what, time.monotonic)
    while not deadline.met(value := predicate()):
        time.sleep(interval_s)
    return value


async def eventually(predicate: Callable[[], T], timeout_s: float, what: What,
                     interval_s: float = 0.005) -> T:
    """:func:`wait_for` on the event loop: the other tasks run while it polls."""
    deadline = _Deadline(timeout_s, what, asyncio.get_running_loop().time)
    while not deadline.met(value := predicate()):
        await asyncio.sleep(interval_s)
    return value


async def within(awaitable: Awaitable[T], timeout_s: float, what: What) -> T:
    """Await ``awaitable`` (an event's ``wait()``, a task); fail naming ``what`` after
    ``timeout_s``."""
    try:
        return await asyncio.wait_for(awaitable, timeout_s)
    except TimeoutError:
        raise AssertionError(f"timed out after {timeout_s:g} s waiting for {_said(what)}"
                             ) from None
