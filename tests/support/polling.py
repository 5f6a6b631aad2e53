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


def wait_for(predicate: Callable[[], T], timeout_s: float, what: What,
             interval_s: float = 0.1) -> T:
    """Poll ``predicate`` until it returns something truthy (returned); fail after
    ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {_said(what)}")
        time.sleep(interval_s)


async def eventually(predicate: Callable[[], T], timeout_s: float, what: What,
                     interval_s: float = 0.005) -> T:
    """:func:`wait_for` on the event loop: the other tasks run while it polls."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if loop.time() >= deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {_said(what)}")
        await asyncio.sleep(interval_s)


async def within(awaitable: Awaitable[T], timeout_s: float, what: What) -> T:
    """Await ``awaitable`` (an event's ``wait()``, a task); fail naming ``what`` after
    ``timeout_s``."""
    try:
        return await asyncio.wait_for(awaitable, timeout_s)
    except TimeoutError:
        raise AssertionError(f"timed out after {timeout_s:g} s waiting for {_said(what)}"
                             ) from None
