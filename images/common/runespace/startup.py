"""Start-up and last words of a space process, the same for the Map Manager and the robots.

A space starts as soon as its container does, often before the master's space endpoint answers
on a hundred-container bring-up; so fetching the configuration is retried on connection errors
until a deadline. Whatever ends a space unexpectedly is written to its JSON-lines log (with the
traceback) before the process exits, because the log is what the master collects.
"""

from __future__ import annotations

import sys
import time
import traceback
from collections.abc import Callable

import httpx

from runespace.barrier import SpaceIdentity, fetch_config
from runespace.logs import JsonlLog
from runespace.protocol import SpaceConfig


def config_with_retries(me: SpaceIdentity, deadline_s: float = 600.0,
                        fetch: Callable[[SpaceIdentity], SpaceConfig] | None = None,
                        sleep: Callable[[float], None] = time.sleep) -> SpaceConfig:
    """The space's configuration; transient HTTP errors are retried until ``deadline_s``."""
    fetch = fetch or (lambda who: fetch_config(who, timeout_s=300))
    end = time.monotonic() + deadline_s
    while True:
        try:
            return fetch(me)
        except httpx.HTTPError as e:
            if time.monotonic() > end:
                raise
            print(f"{me.space}: configuration not yet available ({e}); retrying",
                  file=sys.stderr)
            sleep(1.0)


def log_crash(log: JsonlLog, where: str) -> None:
    """Record the exception being handled, then flush (call from an ``except`` block)."""
    kind, value, _ = sys.exc_info()
    log.write("crashed", where=where, error=f"{kind.__name__ if kind else '?'}: {value}",
              traceback=traceback.format_exc(limit=8))
    log.flush()
