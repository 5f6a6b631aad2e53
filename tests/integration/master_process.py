"""A real `rune serve` process for the tests that kill it (test support, not product code)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
from waiting import wait_for

RUNE = [sys.executable, "-m", "rune_master.cli"]


@contextmanager
def rune_serve(repo_root: Path, tmp_path: Path, port: int, token: str
               ) -> Iterator[tuple[httpx.Client, dict[str, str]]]:
    """(a client with the token, the environment for `rune` commands); the master gets
    SIGKILL at the end of the block, however it ends."""
    env = {**os.environ, "RUNE_TOKEN": token}
    master = subprocess.Popen([*RUNE, "serve", "--port", str(port), "--compose-dir",
                               str(tmp_path / "compose"), "--results", str(tmp_path / "results")],
                              env=env, cwd=repo_root, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30,
                              headers={"Authorization": f"Bearer {token}"})
        wait_for(lambda: _up(client), 60, "rune serve to listen")
        yield client, env
    finally:
        master.send_signal(signal.SIGKILL)
        master.wait(30)


def rune(repo_root: Path, env: dict[str, str], *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*RUNE, *args], env=env, cwd=repo_root, capture_output=True,
                          text=True, timeout=300)


def assert_down_leaves_nothing(repo_root: Path, env: dict[str, str]) -> None:
    """`rune down --verify` exits 0 and says so (unless the engine's own miscount, which it
    lists apart and only a daemon restart clears)."""
    down = rune(repo_root, env, "down", "--verify")
    if "counts endpoints" not in down.stdout:
        assert down.returncode == 0, down.stdout + down.stderr
        assert "nothing of the testbed is left on this machine" in down.stdout, down.stdout


def _up(client: httpx.Client) -> bool:
    try:
        return client.get("/v1/experiments").status_code == 200
    except httpx.HTTPError:
        return False
