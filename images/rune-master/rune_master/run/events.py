"""A run's events: every one kept (the master's log), and fanned out to live subscribers
(the API's event stream, ``rune run``'s progress bars)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass
class EventLog:
    """Every event of a run, kept for the log tarball and fanned out to live subscribers."""

    events: list[dict] = field(default_factory=list)
    subscribers: set[asyncio.Queue] = field(default_factory=set)
    #: called with every event as it is published (the live Foxglove server); each must return
    #: at once and never raise
    listeners: list[Callable[[dict], None]] = field(default_factory=list)

    def publish(self, event: dict) -> None:
        event = {"time": time.time(), **event}
        self.events.append(event)
        for queue in list(self.subscribers):
            queue.put_nowait(event)
        for listener in list(self.listeners):
            listener(event)
