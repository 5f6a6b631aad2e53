"""What each space's container used while the experiment stepped: CPU time and memory, from its
cgroup.

A robot's step lines say where its Python process spent CPU (robot.space); the cgroup counts
everything the container did, the interpreter's idle wake-ups and the kernel's work on its
behalf included, which is what decides how many robots fit on a core. The counters are read
at the release of barrier 0 (every space has started; start-up is not counted) and when the
stepping ends: CPU as the difference, memory (resident, anonymous) as it is at the end.

The cgroup of a container is found from its init's ``/proc/<pid>/cgroup``, so this works on
the host whose kernel runs the container (one host; across a swarm each node's agent would
have to read its own, which it does not yet).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

CGROUP_ROOT = Path("/sys/fs/cgroup")


@dataclass(frozen=True, slots=True)
class Usage:
    cpu_s: float  # CPU time since the container started
    rss_mib: float | None  # resident anonymous memory now (None: not readable)


def _cgroup_paths(pid: int, proc: Path) -> dict[str, str]:
    """controller → its cgroup path for ``pid`` (``""`` is cgroup v2's unified one)."""
    out: dict[str, str] = {}
    for line in (proc / str(pid) / "cgroup").read_text().splitlines():
        _, controllers, path = line.split(":", 2)
        for c in controllers.split(",") if controllers else [""]:
            out[c] = path
    return out


def _stat(path: Path, keys: tuple[str, ...]) -> int | None:
    with contextlib.suppress(OSError):
        for line in path.read_text().splitlines():
            key, _, value = line.partition(" ")
            if key in keys:
                return int(value)
    return None


def usage_of(pid: int, proc: Path = Path("/proc"), root: Path = CGROUP_ROOT) -> Usage | None:
    """The container's counters by the pid of a process in it; None if they cannot be read."""
    try:
        paths = _cgroup_paths(pid, proc)
    except (OSError, ValueError):
        return None
    rss = None
    if "cpuacct" in paths:  # cgroup v1
        try:
            cpu_s = int((root / "cpuacct" / paths["cpuacct"].lstrip("/") / "cpuacct.usage")
                        .read_text()) / 1e9
        except (OSError, ValueError):
            return None
        if "memory" in paths:
            rss = _stat(root / "memory" / paths["memory"].lstrip("/") / "memory.stat",
                        ("total_rss", "rss"))
    elif "" in paths:  # cgroup v2
        unified = root / paths[""].lstrip("/")
        usec = _stat(unified / "cpu.stat", ("usage_usec",))
        if usec is None:
            return None
        cpu_s = usec / 1e6
        rss = _stat(unified / "memory.stat", ("anon",))
    else:
        return None
    return Usage(cpu_s, None if rss is None else rss / 2**20)


class SpacesUsage:
    """Each space's counters at the start of the stepping and at its end."""

    def __init__(self, pids: dict[str, int], proc: Path = Path("/proc"),
                 root: Path = CGROUP_ROOT) -> None:
        self.pids = pids
        self._read = lambda pid: usage_of(pid, proc, root)
        self._start: dict[str, Usage] = {}
        self.result: dict | None = None

    def start(self) -> None:
        self._start = {s: u for s, pid in self.pids.items() if (u := self._read(pid))}

    def stop(self, steps: int) -> dict | None:
        """Per space: CPU over the stepping (s, and ms per step) and memory at its end; None if
        the stepping never began. Only the first call counts (the run ends once)."""
        if self.result is not None or not self._start or steps <= 0:
            return self.result
        spaces = {}
        for space, first in self._start.items():
            last = self._read(self.pids[space])
            if last is None:  # it exited already (a fault killed it)
                continue
            cpu = last.cpu_s - first.cpu_s
            spaces[space] = {"cpu_s": round(cpu, 3), "cpu_ms_per_step": round(cpu * 1e3 / steps, 4),
                             "rss_mib": None if last.rss_mib is None else round(last.rss_mib, 2)}
        self.result = {"steps": steps, "spaces": spaces}
        return self.result
