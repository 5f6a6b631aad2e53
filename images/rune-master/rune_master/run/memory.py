"""Peak memory of a run, sampled once a second: the host's, the containers' and the master's.

* host: MemTotal − MemAvailable (what the kernel could not give back), before the run and at its
  peak, so the difference is what the testbed took;
* containers: the resident memory of every container together (``total_rss`` of Docker's
  cgroup, cgroup v1 or v2), at its peak; absent where the cgroup is not readable;
* master: this process's peak resident set.
"""

from __future__ import annotations

import asyncio
import contextlib
import resource
from pathlib import Path

MEMINFO = Path("/proc/meminfo")
DOCKER_CGROUPS = (Path("/sys/fs/cgroup/memory/docker/memory.stat"),  # v1
                  Path("/sys/fs/cgroup/system.slice/memory.stat"))  # v2, systemd driver


def host_used_mb(meminfo: Path = MEMINFO) -> float:
    fields = {}
    for line in meminfo.read_text().splitlines():
        key, value = line.split(":", 1)
        fields[key] = int(value.split()[0])  # kB
    return (fields["MemTotal"] - fields["MemAvailable"]) / 1024


def containers_rss_mb(stats: tuple[Path, ...] = DOCKER_CGROUPS) -> float | None:
    for path in stats:
        with contextlib.suppress(OSError):
            for line in path.read_text().splitlines():
                key, value = line.split()
                if key in ("total_rss", "anon"):  # v1 hierarchy total, v2 anonymous memory
                    return int(value) / 2**20
    return None


class MemoryWatch:
    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self.host_before_mb = host_used_mb()
        self.host_peak_mb = self.host_before_mb
        self.containers_peak_mb: float | None = None
        self._task: asyncio.Task | None = None

    def sample(self) -> None:
        self.host_peak_mb = max(self.host_peak_mb, host_used_mb())
        rss = containers_rss_mb()
        if rss is not None:
            self.containers_peak_mb = max(self.containers_peak_mb or 0.0, rss)

    async def _loop(self) -> None:
        while True:
            self.sample()
            await asyncio.sleep(self.period_s)

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._loop())

    def stop(self) -> dict:
        if self._task is not None:
            self._task.cancel()
        self.sample()
        return {
            "host_used_before_mb": round(self.host_before_mb, 1),
            "host_used_peak_mb": round(self.host_peak_mb, 1),
            "testbed_peak_mb": round(self.host_peak_mb - self.host_before_mb, 1),
            "containers_rss_peak_mb": (None if self.containers_peak_mb is None
                                       else round(self.containers_peak_mb, 1)),
            "master_rss_peak_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                                        / 1024, 1),
        }
