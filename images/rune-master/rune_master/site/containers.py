"""The container runtime behind the testbed: a small interface, Docker behind it today.

containerlab and Kathará put their engine behind an interface and watched it grow to 30+ methods
that every fake then had to implement; this one (:class:`Runtime`, 16 calls) stays at what a
site needs of an engine: its nodes and subnets; make a network, run a space, find its
addresses and its network namespace (:class:`channel.netns.Netns`); a fault's kill, pause or
thaw; the end of a space (wait for it, take it off a network, its logs, its removal); remove
by label; and the swarm it manages, if it is a manager.
The Docker client is injected (no ``docker.from_env()`` inside constructors), so tests choose.

What a space container may do is decided once, in :mod:`rune_master.site.resources`.

The spaces of one image share one read-only copy of its runtime, kept from run to run
(:mod:`rune_master.site.shared_runtime` says why and how).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from ipaddress import IPv4Network
from typing import TYPE_CHECKING, Protocol

import docker
import docker.errors
import docker.types
from docker.models.containers import Container
from docker.models.networks import Network

from channel.netns import LocalNetns, Netns
from rune_master.defaults import TIMEOUTS, Timeouts
from rune_master.site import shared_runtime
from rune_master.site.labels import ROLE_KEY, SPACE_KEY, experiment_labels, selector
from rune_master.site.placement import Node
from rune_master.site.resources import (
    ExitStatus,
    Leftover,
    Progress,
    Removed,
    SpaceSpec,
    ignore_gone,
    space_create_options,
)
from rune_master.site.subnets import SubnetInUse, gateway_of, host_routes
from runespace.logs import SPACE_LOG_DIR

if TYPE_CHECKING:
    from rune_master.site.swarm.services import Swarm


def engine_nodes(client: docker.DockerClient) -> tuple[list[Node], str, bool]:
    """The engine's nodes, the master's own node, and whether the engine is a swarm manager."""
    info = client.info()
    swarm = info.get("Swarm") or {}
    if swarm.get("LocalNodeState") != "active" or not swarm.get("ControlAvailable"):
        return [Node(str(info.get("Name", "local")))], str(info.get("Name", "local")), False
    nodes, local = [], ""
    for n in client.nodes.list():
        a = n.attrs
        hostname = a["Description"]["Hostname"]
        state, availability = a["Status"]["State"], a["Spec"].get("Availability", "active")
        why = "" if state == "ready" and availability == "active" else (
            state if state != "ready" else availability)
        nodes.append(Node(hostname, a["Status"].get("Addr", ""), not why, why))
        if a["ID"] == swarm.get("NodeID"):
            local = hostname
    return nodes, local, True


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
    def archive(self, container: str, path: str) -> bytes | None: ...
    def wait_stopped(self, container: str, timeout_s: float) -> bool: ...
    def control(self, container: str, op: str) -> None: ...
    def detach(self, container: str, network: str) -> None: ...
    def terminate(self, container: str) -> None: ...
    def program_output(self, container: str) -> bytes | None: ...
    def exit_status(self, container: str) -> ExitStatus | None: ...
    def remove_stopped(self, container: str) -> None: ...
    def in_use(self) -> bool: ...
    def remove(self, experiment: str | None = None,
               progress: Progress | None = None) -> Removed: ...
    def swarm(self, timeouts: Timeouts = TIMEOUTS) -> Swarm: ...


#: Containers stopped or removed at once. The engine serialises much of this internally; a few
#: requests in flight hide its latency without piling work on two cores.
TEARDOWN_CONCURRENCY = 8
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
        return engine_nodes(self.client)

    def swarm(self, timeouts: Timeouts = TIMEOUTS) -> Swarm:
        """The swarm this engine manages: its services, overlays and tasks."""
        from rune_master.site.swarm.services import Swarm

        return Swarm(self.client, timeouts)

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
            # on the experiment network a robot answers to its space's name (the engine's DNS:
            # a free-running program reaches its peers as ``iperf3 -c srv``)
            self.client.networks.get(net).connect(container, aliases=[spec.space])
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

    def wait_stopped(self, container: str, timeout_s: float) -> bool:
        """Until the container has stopped (and the engine released its network, which it
        does before it says so); False if it still runs after ``timeout_s``."""
        return wait_stopped(self.client, container, timeout_s)

    def control(self, container: str, op: str) -> None:
        """A fault on the container: ``kill`` (SIGKILL), ``pause`` (freeze), ``unpause``."""
        if op not in CONTROL_OPS:
            raise ValueError(f"unknown container operation {op!r}")
        getattr(self.client.containers.get(container), op)()

    def terminate(self, container: str) -> None:
        """SIGTERM to the container's program (a free-running space's stop: it keeps no
        barrier to be told at); the stop's wait kills what ignores it."""
        self.client.api.kill(container, signal="SIGTERM")

    def program_output(self, container: str) -> bytes | None:
        """What the container's program wrote to stdout and stderr, each line stamped by the
        engine; None when the container is gone."""
        try:
            return self.client.api.logs(container, stdout=True, stderr=True, timestamps=True)
        except docker.errors.NotFound:
            return None

    def exit_status(self, container: str) -> ExitStatus | None:
        """How the container's program ended; None while it runs (or when it is gone)."""
        try:
            state = self.client.api.inspect_container(container)["State"]
        except docker.errors.NotFound:
            return None
        if state.get("Running") or state.get("Status") in ("created", "restarting"):
            return None
        return ExitStatus(int(state.get("ExitCode", -1)), str(state.get("FinishedAt", "")),
                          bool(state.get("OOMKilled")))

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
        return bool(self.client.containers.list(all=True, filters=selector(), ignore_removed=True))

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
        # ignore_removed: another run may remove its containers while these are listed
        containers = self.client.containers.list(all=True, filters=filters, ignore_removed=True)
        networks = self.client.networks.list(filters=filters)
        self._each(containers, self._stop, done, "container", "stopping", report)
        for net in networks:
            self._disconnect_all(net, containers)
        self._each(containers, self._remove_container, done, "container", "removing", report)
        done.containers = [c.name for c in containers
                           if c.name not in {x.name for x in done.left}]
        volumes = self.client.volumes.list(filters=filters)
        with ThreadPoolExecutor(TEARDOWN_CONCURRENCY, thread_name_prefix="teardown") as pool:
            removing = [pool.submit(ignore_gone, lambda v=v: v.remove(force=True))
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
                ignore_gone(lambda: c.remove(force=True, v=True))
                return
            except docker.errors.APIError as e:
                if e.status_code != 409:  # 409: another teardown is already removing it
                    raise
                time.sleep(pause)
        ignore_gone(lambda: c.remove(force=True, v=True))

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
                ignore_gone(net.remove)
                return None
            except docker.errors.APIError as e:
                if e.status_code != 403:  # 403: the network still has active endpoints
                    return Leftover("network", str(net.name), str(e.explanation or e))
                error = e
            self._disconnect_all(net, ())
            time.sleep(pause)
        try:
            ignore_gone(net.remove)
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


