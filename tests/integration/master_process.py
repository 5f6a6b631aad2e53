"""A real `rune serve` process for the tests that kill it (test support, not product code).

The machine may be running other experiments meanwhile (other masters, other users' runs, on
the same engine): what these tests look for after the crash is this master's and this
experiment's, found by label, by pid, and in the host's own namespace, never "anything of the
testbed on the machine", which another run would make true or false at any moment. So the
clean-up is `rune down --experiment`, which leaves the other runs alone.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import docker
import httpx
from leftovers import assert_nothing_left
from waiting import wait_for

from rune_master.ops import verify
from rune_master.site.labels import selector

RUNE = [sys.executable, "-m", "rune_master.cli"]


@contextmanager
def rune_serve(repo_root: Path, tmp_path: Path, port: int, token: str,
               inputs: list[Path] | None = None
               ) -> Iterator[tuple[httpx.Client, dict[str, str], subprocess.Popen]]:
    """(a client with the token, the environment for `rune` commands, the master's process);
    the master gets SIGKILL at the end of the block, however it ends. ``inputs``: its
    ``--inputs`` folders (none given: its default, the shipped scenarios)."""
    env = {**os.environ, "RUNE_TOKEN": token}
    folders = [arg for folder in inputs or () for arg in ("--inputs", str(folder))]
    master = subprocess.Popen([*RUNE, "serve", "--port", str(port), "--compose-dir",
                               str(tmp_path / "compose"), "--results", str(tmp_path / "results"),
                               *folders],
                              env=env, cwd=repo_root, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30,
                              headers={"Authorization": f"Bearer {token}"})
        wait_for(lambda: _up(client), 60, "rune serve to listen")
        yield client, env, master
    finally:
        master.send_signal(signal.SIGKILL)
        master.wait(30)


def rune(repo_root: Path, env: dict[str, str], *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*RUNE, *args], env=env, cwd=repo_root, capture_output=True,
                          text=True, timeout=300)


@dataclass(frozen=True)
class Process:
    """A process by pid and start time (a pid the kernel hands out again is another one)."""

    pid: int
    start: int  # clock ticks after boot

    def alive(self) -> bool:
        """Running (a zombie has ended: only its exit status waits for its parent)."""
        stat = _stat(self.pid)
        return stat is not None and int(stat[19]) == self.start and stat[0] != "Z"

    def describe(self) -> str:
        stat = _stat(self.pid)
        if stat is None or int(stat[19]) != self.start:
            return f"pid {self.pid}: gone"
        cmdline = _read(Path(f"/proc/{self.pid}/cmdline")).replace("\0", " ").strip()
        return f"pid {self.pid}: state {stat[0]}, parent {stat[1]}: {cmdline}"


def schedulers_of(master: int) -> list[Process]:
    """The nfqueue shaper's scheduler processes the master (pid) started: its children."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        stat = _stat(int(d.name))
        if stat is not None and int(stat[1]) == master \
                and verify.SCHEDULER_MODULE in _read(d / "cmdline"):
            found.append(Process(int(d.name), int(stat[19])))
    return found


def assert_schedulers_exit(schedulers: list[Process], timeout_s: float = 30.0) -> None:
    """Each goes with its master: its control socket closed when the master died."""
    for s in schedulers:
        wait_for(lambda s=s: not s.alive(), timeout_s,
                 lambda s=s: f"the shaper's scheduler to exit with its master: {s.describe()}")


def assert_down_leaves_nothing_of(repo_root: Path, env: dict[str, str],
                                  client: docker.DockerClient, experiment: str,
                                  schedulers: list[Process]) -> None:
    """`rune down --experiment` finds the experiment by its labels alone and removes it; then
    nothing of it is left: no labelled resource, none of its master's schedulers, none of the
    testbed's nft tables in the host's own namespace (the spaces' namespaces, which hold the
    shaper's and the CONDUITs' tables, go with the containers). The engine's own miscount
    (moby/moby#42119) is said apart, as ``rune down`` does, and tolerated."""
    containers = len(client.containers.list(all=True, filters=selector(experiment)))
    networks = len(client.networks.list(filters=selector(experiment)))
    down = rune(repo_root, env, "down", "--experiment", experiment)
    said = down.stdout + down.stderr
    miscount = "counts endpoints" in down.stdout
    assert down.returncode == 0 or miscount, said
    removed = f"removed {containers} containers, " + ("" if miscount else f"{networks} networks")
    assert down.stdout.strip().startswith(removed), f"expected {removed!r}: {said}"
    host = os.stat("/proc/self/ns/net").st_ino
    left = [t.line() for t in verify.traces(client)
            if (t.kind == "process" and t.name in {f"pid {s.pid}" for s in schedulers})
            or (t.kind == "nft" and _inode(t.detail) == host)]
    assert not left, "after `rune down`: " + "; ".join(left)
    assert_nothing_left(client, experiment)


def _stat(pid: int) -> list[str] | None:
    """/proc/PID/stat from its state on (field 3): state, ppid, … starttime at [19]."""
    text = _read(Path(f"/proc/{pid}/stat"))
    return text.rsplit(")", 1)[1].split() if text else None


def _read(path: Path) -> str:
    try:
        return path.read_bytes().decode(errors="replace")
    except OSError:  # gone meanwhile, or not ours to read
        return ""


def _inode(path: str) -> int | None:
    try:
        return os.stat(path).st_ino
    except OSError:
        return None


def _up(client: httpx.Client) -> bool:
    try:
        return client.get("/v1/experiments").status_code == 200
    except httpx.HTTPError:
        return False
