"""What the testbed makes on an engine, as plain data: a space's container and its envelope,
and what a teardown removed or left behind.

What a space container may do is decided here, once, by :func:`space_create_options`: no
``--privileged``, every capability dropped, ``no-new-privileges``, no Docker socket, bounded CPU,
memory and pids. Shaping a robot's WLAN happens from outside its namespace (see
:mod:`channel.shaper`), so a robot needs no capability at all. A swarm's services carry the same
envelope (:func:`rune_master.site.swarm.services.space_service_options`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import docker.errors
import docker.types

from rune_master.site import shared_runtime
from rune_master.site.labels import ROLE_KEY, SPACE_KEY, experiment_labels
from runespace.logs import SPACE_LOG_DIR


@dataclass(frozen=True, slots=True)
class Limits:
    """Resource limits of one space container (the thesis ran one space per PC)."""

    cpus: float = 1.0
    memory_mb: int = 256
    pids: int = 256
    cpu_shares: int = 1024  # the weight of its CPU time against the other spaces' (cgroup)


#: The Map Manager is the critical path of every step: it senses, then sends each robot its
#: frame, and every frame wakes a robot that starts its own step. At equal weight it was
#: preempted by the robots it had just woken: sending 100 frames took 70 ms (p50) of wall time
#: for 13 ms of its own CPU in scenario 5 on 2 cores. A higher weight lets it finish first.
DEFAULT_LIMITS: dict[str, Limits] = {"map_manager": Limits(cpu_shares=16384)}


def container_name(experiment: str, space: str) -> str:
    """The container of one space (names are per experiment, so runs never collide)."""
    return f"rune-{experiment}-{space}"


@dataclass(frozen=True, slots=True)
class SpaceSpec:
    """Everything needed to start one space: plain data, built from the experiment definition."""

    experiment: str
    space: str
    kind: str  # module kind: "robot", "mapmanager", or a user-registered one
    image: str
    networks: Sequence[str]  # the first one is attached at create time, the rest on connect
    environment: Mapping[str, str] = field(default_factory=dict)
    command: Sequence[str] | None = None
    entrypoint: Sequence[str] | None = None
    limits: Limits = Limits()
    #: a robot that routes (``network.forwarding``): IP forwarding and CAP_NET_ADMIN in its own
    #: namespace, and nothing more; only with the per-receiver medium, whose shaping is on the
    #: bridge, out of its reach
    forwarding: bool = False
    #: IPv6 on its interfaces (the engine turns it off on networks without IPv6): the
    #: per-receiver medium carries link-local IPv6 (neighbour discovery, routing daemons)
    ipv6: bool = False
    #: the id of the image whose kept runtime it mounts read-only (``shared_runtime``); empty:
    #: it reads its own image's
    runtime_id: str = ""

    @property
    def container_name(self) -> str:
        return container_name(self.experiment, self.space)

    @property
    def shared_runtime(self) -> dict[str, str]:
        """Path in the container → the volume holding its image's copy of it (none unless
        ``runtime_id``)."""
        return shared_runtime.volume_names(self.runtime_id) if self.runtime_id else {}

    @property
    def log_volume(self) -> str:
        """The volume its logs go to (:data:`runespace.logs.SPACE_LOG_DIR`), on one engine. On
        the engine's own storage, not the container's: with fuse-overlayfs (these machines)
        every flush of the container's filesystem is a round trip through the FUSE daemon
        (44 µs of the robot's CPU a step against 15 µs on a volume, and the daemon's own on
        top). A swarm's services keep their logs in the container: a volume on another node
        is one the master could not remove."""
        return f"{self.container_name}-logs"


def network_sysctls(spec: SpaceSpec) -> dict[str, str]:
    """The namespace's own settings a space starts with (``--sysctl``; net.* is per namespace)."""
    sysctls = {}
    if spec.ipv6 or spec.forwarding:
        sysctls |= {"net.ipv6.conf.all.disable_ipv6": "0",
                    "net.ipv6.conf.default.disable_ipv6": "0"}
    if spec.forwarding:
        # no ICMP redirects: on one shared subnet a relay would send its senders straight to
        # a robot out of their range. And what a routing daemon sets at start (babeld's
        # kernel_setup: forwarding on, redirects and reverse-path filtering off), set here:
        # a container's /proc/sys is read-only, and a daemon that cannot write it stops
        sysctls |= {"net.ipv4.ip_forward": "1", "net.ipv6.conf.all.forwarding": "1",
                    "net.ipv4.conf.all.send_redirects": "0",
                    "net.ipv4.conf.default.send_redirects": "0",
                    "net.ipv4.conf.all.accept_redirects": "0",
                    "net.ipv4.conf.default.accept_redirects": "0",
                    "net.ipv6.conf.all.accept_redirects": "0",
                    "net.ipv4.conf.all.rp_filter": "0", "net.ipv4.conf.default.rp_filter": "0"}
    return sysctls


def space_capabilities(spec: SpaceSpec) -> list[str]:
    """What a space keeps of root's capabilities (after dropping them all): a forwarding
    robot's NET_ADMIN, in its own namespace; nothing for any other."""
    return ["NET_ADMIN"] if spec.forwarding else []


def network_role_options(spec: SpaceSpec) -> dict[str, Any]:
    """What a space's network role adds to its envelope (``cap_add``, ``sysctls``): the same
    keys for a container, a swarm service and a stack file."""
    extra: dict[str, Any] = {}
    if caps := space_capabilities(spec):
        extra["cap_add"] = caps
    if sysctls := network_sysctls(spec):
        extra["sysctls"] = sysctls
    return extra


def space_create_options(spec: SpaceSpec) -> dict[str, Any]:
    """Keyword arguments for ``containers.create``: the security envelope of every space."""
    return {
        **network_role_options(spec),
        "image": spec.image,
        "name": spec.container_name,
        "hostname": spec.space,
        "command": list(spec.command) if spec.command is not None else None,
        "entrypoint": list(spec.entrypoint) if spec.entrypoint is not None else None,
        "environment": dict(spec.environment),
        "labels": experiment_labels(spec.experiment, **{SPACE_KEY: spec.space,
                                                         ROLE_KEY: spec.kind}),
        "network": spec.networks[0],
        "privileged": False,
        "cap_drop": ["ALL"],
        "security_opt": ["no-new-privileges"],
        "nano_cpus": int(spec.limits.cpus * 1e9),
        "cpu_shares": spec.limits.cpu_shares,
        "mem_limit": f"{spec.limits.memory_mb}m",
        "pids_limit": spec.limits.pids,
        "init": True,  # a space's children are reaped and SIGTERM reaches it
        "detach": True,
        "mounts": [docker.types.Mount(target=SPACE_LOG_DIR, source=spec.log_volume,
                                      type="volume"),
                   *(shared_runtime.mounts(spec.runtime_id) if spec.runtime_id else [])],
    }


@dataclass(frozen=True)
class ExitStatus:
    """How a container's program ended: its status, and when (the engine's clock, RFC 3339)."""

    code: int
    finished_at: str
    oom_killed: bool = False

    def as_json(self) -> dict[str, object]:
        return {"exit_code": self.code, "finished_at": self.finished_at,
                "oom_killed": self.oom_killed}


@dataclass(frozen=True)
class Leftover:
    """A resource teardown could not remove, and whether the engine's own bug is the cause."""

    resource: str  # "container", "network" or "volume"
    name: str
    why: str
    #: the engine refuses to remove a network for endpoints it no longer has (moby/moby#42119,
    #: #43286; fixed in Engine 28.1 by #49736): only a restart of the daemon recounts them
    engine_miscount: bool = False

    def text(self) -> str:
        if self.engine_miscount:
            return (f"could not remove {self.resource} {self.name}: the Docker daemon counts "
                    "endpoints on it that no container has (moby/moby#42119); restarting the "
                    "daemon clears it, then `make down`")
        return f"could not remove {self.resource} {self.name}: {self.why}"

    def as_json(self) -> dict[str, object]:
        return {"resource": self.resource, "name": self.name, "why": self.why,
                "engine_miscount": self.engine_miscount}


@dataclass
class Removed:
    """What a teardown removed, and what it left behind."""

    containers: list[str] = field(default_factory=list)
    networks: list[str] = field(default_factory=list)
    volumes: list[str] = field(default_factory=list)
    services: list[str] = field(default_factory=list)
    left: list[Leftover] = field(default_factory=list)

    def summary(self) -> str:
        text = (f"removed {len(self.containers)} containers, {len(self.networks)} networks, "
                f"{len(self.volumes)} volumes")
        if self.services:
            text += f", {len(self.services)} swarm services"
        return text + "".join(f"\n{x.text()}" for x in self.left)


Progress = Callable[[str, int, int], None]  # (what, done, total)


def ignore_gone(action: Callable[[], object]) -> None:
    """Run a removal; something already gone (another cleanup got there first) is fine."""
    with contextlib.suppress(docker.errors.NotFound):
        action()
