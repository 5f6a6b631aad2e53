"""The container runtime behind the testbed: a small interface, Docker behind it today.

containerlab and Kathará put their engine behind an interface and watched it grow to 30+ methods
that every fake then had to implement; this one stays at what bring-up and teardown need:
make a network, run a space, find its network namespace (:class:`channel.netns.Netns`, the one
way into a namespace), exec in it, list and remove by label.
The Docker client is injected (no ``docker.from_env()`` inside constructors), so tests choose.

What a space container may do is decided here, once, by :func:`space_create_options`: no
``--privileged``, every capability dropped, ``no-new-privileges``, no Docker socket, bounded CPU,
memory and pids. Shaping a robot's WLAN happens from outside its namespace (see
:mod:`channel.shaper`), so a robot needs no capability at all.

The spaces of one image share one read-only copy of its runtime, kept from run to run
(:mod:`rune_master.site.shared_runtime` says why and how).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from ipaddress import IPv4Network
from typing import Any, Protocol

import docker
import docker.errors
import docker.types
from docker.models.containers import Container
from docker.models.networks import Network

from channel.netns import LocalNetns, Netns
from rune_master.site import shared_runtime
from rune_master.site.labels import ROLE_KEY, SPACE_KEY, experiment_labels, selector
from rune_master.site.placement import Node
from rune_master.site.subnets import SubnetInUse, gateway_of, host_routes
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
        "mounts": [docker.types.Mount(target=SPACE_LOG_DIR, source=spec.log_volume,
                                      type="volume"),
                   *(shared_runtime.mounts(spec.runtime_id) if spec.runtime_id else [])],
    }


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


class Runtime(Protocol):
    """What the testbed asks of a container engine."""

    def nodes(self) -> tuple[list[Node], str, bool]: ...
    def used_subnets(self) -> list[IPv4Network]: ...
    def create_network(self, experiment: str, name: str, role: str,
                       subnet: IPv4Network) -> str: ...
    def image_id(self, image: str) -> str: ...
    def gateway(self, network: str) -> str: ...
    def run_space(self, spec: SpaceSpec) -> str: ...
    def addresses(self, container: str) -> dict[str, str]: ...
    def netns(self, container: str) -> Netns: ...
    def exec(self, container: str, cmd: Sequence[str]) -> tuple[int, str]: ...
    def archive(self, container: str, path: str) -> bytes | None: ...
    def wait_stopped(self, container: str, timeout_s: float) -> bool: ...
    def control(self, container: str, op: str) -> None: ...
    def detach(self, container: str, network: str) -> None: ...
    def remove_stopped(self, container: str) -> None: ...
    def in_use(self) -> bool: ...
    def remove(self, experiment: str | None = None,
               progress: Progress | None = None) -> Removed: ...


#: Containers stopped or removed at once. The engine serialises much of this internally; a few
#: requests in flight hide its latency without piling work on two cores.
TEARDOWN_CONCURRENCY = 8
#: How long the nodes may take to end the tasks of an experiment's removed services.
SERVICE_TASKS_TIMEOUT_S = 30.0
#: A space that ignores SIGTERM this long is killed (spaces exit at the Stop, before teardown).
STOP_TIMEOUT_S = 2
#: What a fault may do to a space's container (``Runtime.control``).
CONTROL_OPS = ("kill", "pause", "unpause")
#: Tries to remove a network, with the pause after each failed one.
NETWORK_RETRY_S = (0.2, 0.5, 1.0, 2.0)
OVERLAY_RETRY_S = (0.5, 1.0, 2.0, 2.0, 5.0, 5.0, 10.0, 10.0, 15.0)


class DockerRuntime:
    """:class:`Runtime` on a local Docker Engine, through the Docker SDK."""

    def __init__(self, client: docker.DockerClient) -> None:
        self.client = client
        self.runtimes = shared_runtime.SharedRuntimes(client)

    def nodes(self) -> tuple[list[Node], str, bool]:
        """The engine's nodes, the master's own, and whether the engine is a swarm manager."""
        from rune_master.site.swarm.services import engine_nodes

        return engine_nodes(self.client)

    def used_subnets(self) -> list[IPv4Network]:
        """Every subnet the engine's networks hold, and the host's routes."""
        used = host_routes()
        for net in self.client.networks.list():
            for config in (net.attrs.get("IPAM") or {}).get("Config") or []:
                with contextlib.suppress(KeyError, ValueError):
                    used.append(IPv4Network(config["Subnet"], strict=False))
        return used

    def create_network(self, experiment: str, name: str, role: str,
                       subnet: IPv4Network) -> str:
        """A bridge network on its own ``subnet`` that no outside host can reach."""
        ipam = docker.types.IPAMConfig(pool_configs=[
            docker.types.IPAMPool(subnet=str(subnet), gateway=gateway_of(subnet))])
        try:
            net: Network = self.client.networks.create(
                name, driver="bridge", internal=True, check_duplicate=True, ipam=ipam,
                labels=experiment_labels(experiment, **{ROLE_KEY: role}))
        except docker.errors.APIError as e:
            if "overlap" in str(e.explanation or e):
                raise SubnetInUse(f"{subnet} for {name}: {e.explanation}") from e
            raise
        return str(net.name)

    def image_id(self, image: str) -> str:
        """The id of the image the engine runs for ``image``."""
        return self.runtimes.image_id(image)

    def gateway(self, network: str) -> str:
        """The host's address on a network: where the master listens for that network's spaces."""
        config = self.client.networks.get(network).attrs["IPAM"]["Config"]
        return str(config[0]["Gateway"])

    def run_space(self, spec: SpaceSpec) -> str:
        """Create its log volume, create, connect and start a space's container; returns its
        name."""
        self.client.volumes.create(spec.log_volume, labels=experiment_labels(
            spec.experiment, **{SPACE_KEY: spec.space, ROLE_KEY: "logs"}))
        if spec.runtime_id:
            self.runtimes.ensure(spec.image, spec.runtime_id)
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

    def netns(self, container: str) -> Netns:
        """The container's network namespace (that of its init, by pid, on this host)."""
        c = self.client.containers.get(container)
        pid = int(c.attrs["State"]["Pid"])
        if pid <= 0:
            raise RuntimeError(f"container {container} is not running")
        return LocalNetns.of_pid(pid)

    def exec(self, container: str, cmd: Sequence[str]) -> tuple[int, str]:
        result = self.client.containers.get(container).exec_run(list(cmd))
        return int(result.exit_code), result.output.decode(errors="replace")

    def wait_stopped(self, container: str, timeout_s: float) -> bool:
        """Until the container has stopped (and the engine released its network, which it
        does before it says so); False if it still runs after ``timeout_s``."""
        return wait_stopped(self.client, container, timeout_s)

    def control(self, container: str, op: str) -> None:
        """A fault on the container: ``kill`` (SIGKILL), ``pause`` (freeze), ``unpause``."""
        if op not in CONTROL_OPS:
            raise ValueError(f"unknown container operation {op!r}")
        getattr(self.client.containers.get(container), op)()

    def detach(self, container: str, network: str) -> None:
        """Take a running container off a network (its endpoint released now, not at its
        exit). Best effort: what fails is left to the exit."""
        with contextlib.suppress(docker.errors.APIError, OSError):
            self.client.api.disconnect_container_from_network(container, network)

    def remove_stopped(self, container: str) -> None:
        """Remove a space's container and its log volume once it has stopped and its logs
        are out, while the next space stops: off every network first (for a stopped container
        that only edits its configuration, so the removal touches no network, as in
        :meth:`remove`). Best effort: whatever is left goes with the rest of the experiment."""
        api = self.client.api
        with contextlib.suppress(docker.errors.APIError):
            state = api.inspect_container(container)
            if state["State"]["Running"]:
                return  # not stopped (a wait that timed out): the teardown stops it
            for network in (state.get("NetworkSettings") or {}).get("Networks") or {}:
                api.disconnect_container_from_network(state["Id"], network, force=True)
            api.remove_container(state["Id"], v=True)
            for mount in state.get("Mounts") or []:
                if mount.get("Destination") == SPACE_LOG_DIR and mount.get("Name"):
                    api.remove_volume(mount["Name"])

    def in_use(self) -> bool:
        """Whether any experiment (of any master) still has a container on this engine."""
        return bool(self.client.containers.list(all=True, filters=selector()))

    def archive(self, container: str, path: str) -> bytes | None:
        """A tar of ``path`` in the container (running or exited); None if it has none."""
        try:
            stream, _ = self.client.containers.get(container).get_archive(path)
        except docker.errors.NotFound:
            return None
        return b"".join(stream)

    def remove(self, experiment: str | None = None,
               progress: Progress | None = None) -> Removed:
        """Remove our containers, networks and volumes (of one experiment, or all of them).

        In the order that gives the engine least to get wrong: stop every container (its
        endpoints are released as it stops), disconnect every container from every network of
        ours (a stopped container's disconnect only edits its configuration, so the removal
        touches no network), remove the containers a few at a time, then the networks, retried
        while anything still hangs on them, and the volumes meanwhile (each is a tree of files
        to delete: the shared runtime's are hundreds of megabytes).
        """
        filters = selector(experiment)
        done = Removed()
        report = progress or (lambda what, i, n: None)
        self._remove_services(filters, done, report)
        containers = self.client.containers.list(all=True, filters=filters)
        networks = self.client.networks.list(filters=filters)
        self._each(containers, self._stop, done, "container", "stopping", report)
        for net in networks:
            self._disconnect_all(net, containers)
        self._each(containers, self._remove_container, done, "container", "removing", report)
        done.containers = [c.name for c in containers
                           if c.name not in {x.name for x in done.left}]
        volumes = self.client.volumes.list(filters=filters)
        with ThreadPoolExecutor(TEARDOWN_CONCURRENCY, thread_name_prefix="teardown") as pool:
            removing = [pool.submit(_ignore_gone, lambda v=v: v.remove(force=True))
                        for v in volumes]
            for i, net in enumerate(networks, start=1):
                left = self._remove_network(net)
                if left is None:
                    done.networks.append(str(net.name))
                else:
                    done.left.append(left)
                report("removing networks", i, len(networks))
            for i, (v, removed) in enumerate(zip(volumes, removing, strict=True), start=1):
                removed.result()
                done.volumes.append(str(v.name))
                report("removing volumes", i, len(volumes))
        return done

    def _remove_services(self, filters: dict, done: Removed, progress: Progress) -> None:
        """On a swarm manager: the experiment's services first (their tasks go on every node;
        the overlays are free once they have)."""
        try:
            services = self.client.services.list(filters=filters)
        except docker.errors.APIError:  # not a swarm manager: there are none
            return
        for i, service in enumerate(services, start=1):
            try:
                _ignore_gone(service.remove)
                done.services.append(str(service.name))
            except docker.errors.APIError as e:
                done.left.append(Leftover("service", str(service.name),
                                          str(e.explanation or e)))
            progress("removing services", i, len(services))
        self._wait_tasks_gone({s.id for s in services}, progress)

    def _wait_tasks_gone(self, services: set[str], progress: Progress) -> None:
        """Until the manager lists no task of ``services``: each node removes its tasks'
        containers on its own, a little later, and a run is not over while a node still holds
        one (the agent's, on the host network, holds no overlay that would make us wait)."""
        deadline = time.monotonic() + SERVICE_TASKS_TIMEOUT_S
        first = None
        while services and time.monotonic() < deadline:
            try:  # a removed service can no longer be a filter: every task, then ours
                left = sum(1 for t in self.client.api.tasks() if t.get("ServiceID") in services)
            except docker.errors.APIError:
                return
            first = left if first is None else first
            progress("tasks ending", (first or 0) - left, first or 0)
            if not left:
                return
            time.sleep(0.2)

    @staticmethod
    def _each(containers: Sequence[Container], action: Callable[[Container], None],
              done: Removed, resource: str, what: str, progress: Progress) -> None:
        """``action`` on every container, a few at a time; failures become leftovers."""
        if not containers:
            return

        def one(c: Container) -> None:
            try:
                action(c)
            except docker.errors.APIError as e:
                done.left.append(Leftover(resource, str(c.name), str(e.explanation or e)))

        with ThreadPoolExecutor(TEARDOWN_CONCURRENCY, thread_name_prefix="teardown") as pool:
            for i, _ in enumerate(pool.map(one, containers), start=1):
                progress(what, i, len(containers))

    @staticmethod
    def _stop(c: Container) -> None:
        """Stop a container that still runs; one that will not stop is removed by force."""
        with contextlib.suppress(docker.errors.APIError):
            c.reload()
            if c.status == "paused":  # a fault froze it: it could not take the signal
                c.unpause()
            if c.status in ("running", "paused", "restarting"):
                c.stop(timeout=STOP_TIMEOUT_S)

    def _disconnect_all(self, net: Network, containers: Iterable[Container]) -> None:
        """Every endpoint off ``net``: those it lists, and every container of ours on it."""
        with contextlib.suppress(docker.errors.NotFound):
            net.reload()
        names = set(net.attrs.get("Containers") or {})
        names |= {c.id for c in containers
                  if net.name in (c.attrs.get("NetworkSettings") or {}).get("Networks", {})}
        for cid in names:
            with contextlib.suppress(docker.errors.APIError):
                net.disconnect(cid, force=True)

    @staticmethod
    def _remove_container(c: Container) -> None:
        for pause in NETWORK_RETRY_S:
            try:
                _ignore_gone(lambda: c.remove(force=True, v=True))
                return
            except docker.errors.APIError as e:
                if e.status_code != 409:  # 409: another teardown is already removing it
                    raise
                time.sleep(pause)
        _ignore_gone(lambda: c.remove(force=True, v=True))

    def _remove_network(self, net: Network) -> Leftover | None:
        """Remove a network, retried while something still hangs on it; None when it is gone.

        What still refuses after the retries is told apart: endpoints the network still lists
        (something of ours, or a user's container, holds it) from none at all, the engine's
        drifted endpoint count that only a daemon restart fixes.
        """
        error: docker.errors.APIError | None = None
        # an overlay is held until the tasks of the removed services have stopped on every node
        overlay = net.attrs.get("Driver") == "overlay"
        for pause in OVERLAY_RETRY_S if overlay else NETWORK_RETRY_S:
            try:
                _ignore_gone(net.remove)
                return None
            except docker.errors.APIError as e:
                if e.status_code != 403:  # 403: the network still has active endpoints
                    return Leftover("network", str(net.name), str(e.explanation or e))
                error = e
            self._disconnect_all(net, ())
            time.sleep(pause)
        try:
            _ignore_gone(net.remove)
            return None
        except docker.errors.APIError as e:
            error = e
        with contextlib.suppress(docker.errors.NotFound):
            net.reload()
        attached = sorted((v or {}).get("Name", k)
                          for k, v in (net.attrs.get("Containers") or {}).items())
        if attached:
            return Leftover("network", str(net.name), f"still attached: {', '.join(attached)}")
        return Leftover("network", str(net.name), str(error.explanation or error),
                        engine_miscount=not overlay)


def wait_stopped(client: docker.DockerClient, container: str, timeout_s: float) -> bool:
    """Until ``container`` (name or id) on ``client``'s engine has stopped; False on timeout.
    (The low-level call: no inspect before it, which one space at a time would pay 101 times
    at the end of scenario 5.)"""
    try:
        client.api.wait(container, timeout=timeout_s)
    except docker.errors.NotFound:
        return True
    except OSError:  # the SDK's read timed out (requests' errors are OSErrors): it still runs
        return False
    return True


def _ignore_gone(action: Any) -> None:
    """Run a removal; something already gone (another cleanup got there first) is fine."""
    with contextlib.suppress(docker.errors.NotFound):
        action()
