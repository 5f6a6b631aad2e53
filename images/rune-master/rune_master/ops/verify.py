"""What the testbed left on this machine: ``rune verify`` and ``rune down --verify``.

Teardown removes by label; this looks for everything else a run can leave once its containers
are gone, so a crash of the master (or a bug in teardown) is seen rather than assumed away:

* on the engine: labelled containers, networks, volumes and (on a swarm manager) services,
  but the images' kept runtimes (:mod:`rune_master.site.shared_runtime`), a cache as the images are;
* processes: the nfqueue shaper's user-space scheduler (``channel.shaper.scheduler``);
* in every network namespace still alive on the host: the shaper's and the CONDUITs' nft tables
  (the shaper's holds its NFQUEUE rule too; the spaces' namespaces go with their containers; one
  that outlives them, or the host's own, must not carry ours);
* host sysctls the shaper raised (the ARP-table thresholds, ``channel.shaper.neighbours``),
  which ``rune down`` puts back when it removes everything.

The shaper's HTB classes live on the spaces' experiment interfaces, inside the namespaces
looked at here, so a namespace carrying any of ours is reported by its nft table or its rule.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import docker

from channel.capture.taps import NFT_TABLE as CAPTURE_TABLE
from channel.netns import LocalNetns, NetnsError
from channel.shaper import medium, neighbours
from channel.shaper.rules import NFT_TABLE as SHAPER_TABLE
from rune_master.site import shared_runtime
from rune_master.site.conduits import GUARD_PREFIX
from rune_master.site.conduits import NFT_TABLE as CONDUIT_TABLE
from rune_master.site.labels import selector

SCHEDULER_MODULE = "channel.shaper.scheduler"
OUR_TABLES = (SHAPER_TABLE, CONDUIT_TABLE, CAPTURE_TABLE)

#: runs a command in the network namespace at a path (None: this process's), returns stdout
RunIn = Callable[[str | None, Sequence[str]], str]


@dataclass(frozen=True)
class Trace:
    """One thing the testbed left behind."""

    kind: str  # container, network, volume, service, process, nft, sysctl
    name: str
    detail: str = ""

    def line(self) -> str:
        return f"{self.kind:9} {self.name}" + (f"  ({self.detail})" if self.detail else "")


def engine_traces(client: docker.DockerClient) -> list[Trace]:
    """The project's labelled resources that are still on the engine."""
    filters = selector()
    found = [Trace("container", c.name, c.status)
             for c in client.containers.list(all=True, filters=filters, ignore_removed=True)]
    found += [Trace("network", n.name) for n in client.networks.list(filters=filters)]
    found += [Trace("volume", v.name) for v in client.volumes.list(filters=filters)
              if not shared_runtime.is_kept(v.attrs.get("Labels"))]  # a cache, as images are
    with contextlib.suppress(docker.errors.APIError):  # not a manager: it has no services
        found += [Trace("service", s.name) for s in client.services.list(filters=filters)]
    return found


def _cmdline(pid_dir: Path) -> list[str]:
    try:
        return (pid_dir / "cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:  # gone meanwhile, or not ours to read
        return []


def process_traces(proc: Path = Path("/proc")) -> list[Trace]:
    """Scheduler processes still running (the master that started one would have stopped it)."""
    me = os.getpid()
    return [Trace("process", f"pid {d.name}", " ".join(argv).strip())
            for d in proc.iterdir() if d.name.isdigit() and int(d.name) != me
            and SCHEDULER_MODULE in (argv := _cmdline(d))]


def namespaces(proc: Path = Path("/proc"), named: Path = Path("/run/netns")) -> dict[int, str]:
    """Every network namespace alive on this host, a process's or one kept by name (``ip
    netns``): inode → a path to it."""
    found: dict[int, str] = {}
    paths = [d / "ns" / "net" for d in proc.iterdir() if d.name.isdigit()]
    if named.is_dir():
        paths += sorted(named.iterdir())
    for path in paths:
        try:
            found.setdefault(os.stat(path).st_ino, str(path))
        except OSError:  # gone meanwhile
            continue
    return found


def run_in(path: str | None, argv: Sequence[str]) -> str:
    """``argv`` in the namespace at ``path`` (this process's without one), as everything the
    testbed does in a namespace is done (:class:`channel.netns.LocalNetns`: nft through
    libnftables on a thread that entered it); what it printed ('' if it could not run)."""
    try:
        return LocalNetns(path or "/proc/self/ns/net", timeout_s=10).run(argv, check=False).stdout
    except (OSError, NetnsError):
        return ""


def namespace_traces(paths: Iterable[str | None], run: RunIn = run_in) -> list[Trace]:
    """Our nft tables (the shaper's with its NFQUEUE rule) in the namespaces at ``paths``."""
    found = []
    for path in paths:
        where = path or "this namespace"
        for line in run(path, ["nft", "list", "tables"]).splitlines():
            last = line.split()[-1:]
            if last and (last[0] in OUR_TABLES
                         or last[0].startswith((medium.TABLE_PREFIX, GUARD_PREFIX))):
                found.append(Trace("nft", line.strip(), where))
    return found


def sysctl_traces(record: Path = neighbours.RECORD) -> list[Trace]:
    """Host sysctls the shaper raised and nobody has put back."""
    return [Trace("sysctl", path, f"{now}, was {before}")
            for path, (before, now) in neighbours.raised(record).items()]


def traces(client: docker.DockerClient, proc: Path = Path("/proc")) -> list[Trace]:
    """Everything of the testbed's still on this machine (empty: nothing leaked)."""
    return [*engine_traces(client), *process_traces(proc),
            *namespace_traces(namespaces(proc).values()), *sysctl_traces()]


def report(found: list[Trace], kept: dict[str, list[str]] | None = None) -> str:
    """What was found, and the caches kept on purpose (``kept``: image → its volumes)."""
    lines = (["verify: nothing of the testbed is left on this machine"] if not found else
             [f"verify: {len(found)} thing(s) of the testbed left on this machine:",
              *(f"  {t.line()}" for t in found)])
    lines += [f"kept: the runtime of {image} ({len(volumes)} volumes; `make down` removes it)"
              for image, volumes in (kept or {}).items()]
    return "\n".join(lines)
