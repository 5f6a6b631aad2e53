"""The container runtime behind the testbed: a small interface, Docker behind it today.

containerlab and Kathará put their engine behind an interface and watched it grow to 30+ methods
that every fake then had to implement; this one stays at what bring-up and teardown need:
make a network, run a space, find its network namespace, exec in it, list and remove by label.
The Docker client is injected (STYLE: no ``docker.from_env()`` inside constructors).

What a space container may do is decided here, once, by :func:`space_create_options`: no
``--privileged``, every capability dropped, ``no-new-privileges``, no Docker socket, bounded CPU,
memory and pids. Shaping a robot's WLAN happens from outside its namespace (see
:mod:`channel.shaper`), so a robot needs no capability at all.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import docker
import docker.errors
from docker.models.containers import Container
from docker.models.networks import Network

from rune_master.labels import ROLE_KEY, SPACE_KEY, experiment_labels, selector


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

    @property
    def container_name(self) -> str:
        return f"rune-{self.experiment}-{self.space}"


def space_create_options(spec: SpaceSpec) -> dict[str, Any]:
    """Keyword arguments for ``containers.create``: the security envelope of every space."""
    return {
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
    }


class Runtime(Protocol):
    """What the testbed asks of a container engine."""

    def create_network(self, experiment: str, name: str, role: str) -> str: ...
    def gateway(self, network: str) -> str: ...
    def run_space(self, spec: SpaceSpec) -> str: ...
    def addresses(self, container: str) -> dict[str, str]: ...
    def pid(self, container: str) -> int: ...
    def exec(self, container: str, cmd: Sequence[str]) -> tuple[int, str]: ...
    def archive(self, container: str, path: str) -> bytes | None: ...
    def remove(self, experiment: str | None = None) -> dict[str, list[str]]: ...


class DockerRuntime:
    """:class:`Runtime` on a local Docker Engine, through the Docker SDK."""

    def __init__(self, client: docker.DockerClient) -> None:
        self.client = client

    def create_network(self, experiment: str, name: str, role: str) -> str:
        """A bridge network no outside host can reach; returns its name."""
        net: Network = self.client.networks.create(
            name, driver="bridge", internal=True, check_duplicate=True,
            labels=experiment_labels(experiment, **{ROLE_KEY: role}))
        return str(net.name)

    def gateway(self, network: str) -> str:
        """The host's address on a network: where the master listens for that network's spaces."""
        config = self.client.networks.get(network).attrs["IPAM"]["Config"]
        return str(config[0]["Gateway"])

    def run_space(self, spec: SpaceSpec) -> str:
        """Create, connect and start a space's container; returns its name."""
        container: Container = self.client.containers.create(**space_create_options(spec))
        for net in spec.networks[1:]:
            self.client.networks.get(net).connect(container)
        container.start()
        return spec.container_name

    def addresses(self, container: str) -> dict[str, str]:
        """The container's IPv4 address on each network it is attached to."""
        c = self.client.containers.get(container)
        nets = c.attrs["NetworkSettings"]["Networks"]
        return {name: info["IPAddress"] for name, info in nets.items()}

    def pid(self, container: str) -> int:
        """Host pid of the container's init: ``/proc/<pid>/ns/net`` is its network namespace."""
        c = self.client.containers.get(container)
        pid = int(c.attrs["State"]["Pid"])
        if pid <= 0:
            raise RuntimeError(f"container {container} is not running")
        return pid

    def exec(self, container: str, cmd: Sequence[str]) -> tuple[int, str]:
        result = self.client.containers.get(container).exec_run(list(cmd))
        return int(result.exit_code), result.output.decode(errors="replace")

    def archive(self, container: str, path: str) -> bytes | None:
        """A tar of ``path`` in the container (running or exited); None if it has none."""
        try:
            stream, _ = self.client.containers.get(container).get_archive(path)
        except docker.errors.NotFound:
            return None
        return b"".join(stream)

    def remove(self, experiment: str | None = None) -> dict[str, list[str]]:
        """Remove containers, then networks, then volumes carrying our labels."""
        filters = selector(experiment)
        removed: dict[str, list[str]] = {"containers": [], "networks": [], "volumes": [],
                                         "failed": []}
        for c in self.client.containers.list(all=True, filters=filters):
            _ignore_gone(lambda c=c: c.remove(force=True, v=True))
            removed["containers"].append(c.name)
        for n in self.client.networks.list(filters=filters):
            try:
                self._remove_network(n)
            except docker.errors.APIError as e:
                removed["failed"].append(f"network {n.name}: {e.explanation or e}")
                continue
            removed["networks"].append(str(n.name))
        for v in self.client.volumes.list(filters=filters):
            _ignore_gone(lambda v=v: v.remove(force=True))
            removed["volumes"].append(str(v.name))
        return removed


    def _remove_network(self, net: Network) -> None:
        """Remove a network even if something still hangs on it (a container made by a run that
        was dying while we listed, or one not of ours that a user attached)."""
        for _ in range(3):
            try:
                _ignore_gone(net.remove)
                return
            except docker.errors.APIError as e:
                if e.status_code != 403:  # 403: the network still has active endpoints
                    raise
                with contextlib.suppress(docker.errors.NotFound):
                    net.reload()
                    for container_id in list(net.attrs.get("Containers") or {}):
                        with contextlib.suppress(docker.errors.APIError):
                            net.disconnect(container_id, force=True)
        _ignore_gone(net.remove)


def _ignore_gone(action: Any) -> None:
    """Run a removal; something already gone (another cleanup got there first) is fine."""
    with contextlib.suppress(docker.errors.NotFound):
        action()
