"""A space's start-up: the configuration is fetched with retries; a crash is logged."""

from __future__ import annotations

import pytest

from runespace.barrier_client import SpaceIdentity
from runespace.logs import JsonlLog, read_jsonl
from runespace.startup import config_with_retries, log_crash

ME = SpaceIdentity("http://10.0.0.1:8471", "rb01", "token")


def test_connection_errors_are_retried_until_the_configuration_comes():
    calls = []

    def fetch(me):
        calls.append(me.space)
        if len(calls) < 3:
            raise ConnectionRefusedError("connection refused")
        return "config"

    assert config_with_retries(ME, fetch=fetch, sleep=lambda s: None) == "config"
    assert calls == ["rb01"] * 3


def test_past_the_deadline_the_error_is_raised():
    def fetch(me):
        raise ConnectionRefusedError("connection refused")

    with pytest.raises(ConnectionRefusedError):
        config_with_retries(ME, deadline_s=0.0, fetch=fetch, sleep=lambda s: None)


def test_a_crash_is_written_to_the_log_with_its_traceback(tmp_path):
    log = JsonlLog(tmp_path / "rb01.jsonl")
    try:
        raise ConnectionError("the Map Manager closed the management connection")
    except ConnectionError:
        log_crash(log, "step 7")
    (line,) = read_jsonl(tmp_path / "rb01.jsonl")
    assert line["event"] == "crashed" and line["where"] == "step 7"
    assert "ConnectionError" in line["error"] and "Traceback" in line["traceback"]


def test_a_space_ends_at_once_with_its_code_and_its_output_flushed():
    import subprocess
    import sys

    code = ("import atexit, sys; from runespace.startup import exit_now; "
            "atexit.register(lambda: print('interpreter teardown')); "
            "print('last words', end=''); sys.stderr.write('stopped'); exit_now(3)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 3
    assert done.stdout == "last words" and done.stderr == "stopped"
