"""Start-up, step loop and last words of a space process, the same for every kind of space.

A space starts as soon as its container does, often before the master's space endpoint answers
on a hundred-container bring-up; so fetching the configuration is retried on connection errors
until a deadline. Whatever ends a space unexpectedly is written to its JSON-lines log (with the
traceback) before the process exits, because the log is what the master collects. So is a
master that speaks another version of the space protocol: both versions go to the log, the
process exits with status 1 (:data:`PROTOCOL_MISMATCH_EXIT`), and the master has failed this
space on its side already.
"""

from __future__ import annotations

import cProfile
import os
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from runespace.barrier_client import (
    TRANSIENT_ERRORS,
    BarrierClient,
    ExperimentStopped,
    SpaceIdentity,
    fetch_config,
)
from runespace.logs import LOG_DIR, JsonlLog
from runespace.protocol import ProtocolMismatch, Release, Report, SpaceConfig

#: Set (to anything) in a space's environment, its step loop runs under cProfile and the
#: statistics go to ``<log dir>/<space>.prof``, collected with its log (``python -m pstats``).
PROFILE_ENV = "RUNE_PROFILE"


def config_with_retries(me: SpaceIdentity, deadline_s: float = 600.0,
                        fetch: Callable[[SpaceIdentity], SpaceConfig] | None = None,
                        sleep: Callable[[float], None] = time.sleep) -> SpaceConfig:
    """The space's configuration; connection and HTTP errors are retried until ``deadline_s``."""
    fetch = fetch or (lambda who: fetch_config(who, timeout_s=300))
    end = time.monotonic() + deadline_s
    while True:
        try:
            return fetch(me)
        except TRANSIENT_ERRORS as e:
            if time.monotonic() > end:
                raise
            print(f"{me.space}: configuration not yet available ({e}); retrying",
                  file=sys.stderr)
            sleep(1.0)


#: The exit status of a space whose master speaks another protocol version.
PROTOCOL_MISMATCH_EXIT = 1


def start(me: SpaceIdentity, deadline_s: float = 600.0,
          fetch: Callable[[SpaceIdentity], SpaceConfig] | None = None,
          log_dir: Path = LOG_DIR) -> tuple[SpaceConfig, JsonlLog]:
    """A space's configuration and its open log; a master of another protocol version ends
    the space here (:func:`refused`)."""
    log = JsonlLog.for_space(me.space, log_dir)
    try:
        return config_with_retries(me, deadline_s, fetch), log
    except ProtocolMismatch as e:
        refused(log, me.space, e)


def refused(log: JsonlLog, space: str, mismatch: ProtocolMismatch) -> NoReturn:
    """Both versions in the log and on stderr, then exit: the master has put this space out
    of the run already (it refused it), so there is nothing to wait for."""
    log.write("protocol_mismatch", space_protocol=mismatch.space,
              master_protocol=mismatch.master, why=str(mismatch))
    log.close()
    print(f"{space}: {mismatch}", file=sys.stderr)
    raise SystemExit(PROTOCOL_MISMATCH_EXIT)


def exit_now(code: int) -> NoReturn:
    """End a space whose log is written and closed, without the interpreter's own teardown
    (every module and object freed one by one: 50–100 ms for a robot with numpy and fcl
    loaded). The spaces stop one at a time at the end of a run, so that time was paid once per
    space, in a row."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def log_crash(log: JsonlLog, where: str) -> None:
    """Record the exception being handled, then flush (call from an ``except`` block)."""
    kind, value, _ = sys.exc_info()
    log.write("crashed", where=where, error=f"{kind.__name__ if kind else '?'}: {value}",
              traceback=traceback.format_exc(limit=8))
    log.flush()


def run_steps(me: SpaceIdentity, log: JsonlLog, first: Report | None,
              step: Callable[[Release], Report | None],
              last_words: Callable[[], dict] = dict,
              meanwhile: Callable[[int], None] | None = None,
              on_stop: Callable[[str], None] | None = None) -> int:
    """Take part in every step until the master stops the run; returns the last barrier.

    Arrive at barrier 0 with ``first``, then at barrier k+1 with what ``step`` made of the
    release of k. ``meanwhile(k)``, when given, runs once the arrival at barrier k is sent and
    before its release is read: what the space would wait for next anyway, which comes only
    after the release (a robot's frame from the Map Manager), so that the space sleeps and is
    woken once a step, not twice. The Stop is logged with ``last_words()``; a crash is logged
    with its traceback and raised. ``on_stop`` is handed the master's reason for the Stop.
    """
    k = 0
    profiler = cProfile.Profile() if os.environ.get(PROFILE_ENV) else None
    try:
        with BarrierClient(me) as barrier:

            def one_step(report: Report | None) -> Report | None:
                barrier.send_arrival(k, report)
                if meanwhile is not None:
                    meanwhile(k)
                return step(barrier.receive_release(k))

            report = one_step(first)  # barrier 0 ends start-up: not profiled
            k += 1
            if profiler is not None:
                profiler.enable()
            while True:
                report = one_step(report)
                k += 1
    except ExperimentStopped as stop:
        log.write("stopped", step=k, why=str(stop), **last_words())
        print(f"{me.space}: stopped at barrier {k}: {stop}", file=sys.stderr)
        if on_stop is not None:
            on_stop(str(stop))
    except ProtocolMismatch as mismatch:  # the barrier's handshake: a master of another version
        refused(log, me.space, mismatch)
    except Exception:
        log_crash(log, f"step {k}")
        raise
    finally:
        if profiler is not None:
            profiler.disable()
            profiler.dump_stats(log.path.parent / f"{me.space}.prof")
    return k
