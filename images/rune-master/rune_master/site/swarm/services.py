"""Docker Swarm for an experiment that spans several nodes: overlays, one service per space.

When the engine the master talks to (``DOCKER_HOST``, or the Docker context) is a swarm manager
and the definition places spaces on other nodes (:mod:`rune_master.site.placement`), the experiment
runs as swarm services rather than containers:

* the management and experiment networks are attachable overlays with the experiment's own
  subnets and labels; the experiment one is ``internal``; their MTU is the underlay's less
  VXLAN's 50 bytes;
* each space is a service of one replica, pinned to its node (``node.hostname == NAME``), never
  restarted (a space that dies is failed, as on one host), ``endpoint_mode: dnsrr`` (no IPVS on
  these kernels; the robots talk to addresses, not to a virtual IP), with the same security
  envelope as a space container (no capability, an init, bounded CPU and memory), from an
  image the node holds (no registry is asked);
* every node runs the experiment's agent (``rune agent``), a global service on the node's host
  network with the capabilities to enter the spaces' namespaces, the host's ``/proc`` and the
  node's engine socket (for the spaces' logs and the images the node lacks).

Why services and not containers on the overlays: the master has one engine to talk to, the
manager; swarm places, starts and removes the tasks on every node, and a user can read and
deploy the same thing from the stack file the master writes (``compose/generated/<id>/``).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from ipaddress import IPv4Network
from typing import Any

import docker
import docker.errors
import docker.types

from rune_master.defaults import TIMEOUTS, Timeouts
from rune_master.site.labels import ROLE_KEY, SPACE_KEY, experiment_labels, selector
from rune_master.site.resources import (
    Leftover,
    Progress,
    Removed,
    SpaceSpec,
    ignore_gone,
    network_role_options,
)
from rune_master.site.subnets import SubnetInUse, gateway_of

#: VXLAN's header, taken from the underlay's MTU for an overlay's.
VXLAN_OVERHEAD = 50
#: Where the agent finds the host's processes (their namespaces), and its node's engine.
HOST_PROC = "/host/proc"
NODE_SOCKET = "/var/run/docker.sock"
#: The agent's task id (a swarm template), by which it finds its own container to remove.
TASK_ENV = "RUNE_TASK"
TASK_LABEL = "com.docker.swarm.task.id"  # on each task's container, set by the swarm
#: A task's states once it is over (what its node last reported).
ENDED = ("failed", "rejected", "shutdown", "complete", "orphaned")


@dataclass(frozen=True)
class Task:
    """Where a space's service runs now."""

    state: str
    node_id: str
    container_id: str
    pid: int
    addresses: dict[str, str]  # network name → IPv4
    error: str = ""


def service_name(experiment: str, space: str) -> str:
    return f"rune-{experiment}-{space}"


def space_service_options(spec: SpaceSpec, node: str) -> dict[str, Any]:
    """Keyword arguments for ``services.create``: a space container's envelope, as a service
    (a forwarding robot's NET_ADMIN and router sysctls, IPv6 on the medium, as on one host)."""
    return {
        **network_role_options(spec),
        "image": spec.image,
        "name": service_name(spec.experiment, spec.space),
        "hostname": spec.space,
        "command": list(spec.entrypoint) if spec.entrypoint is not None else None,
        "args": list(spec.command) if spec.command is not None else None,
        "env": [f"{k}={v}" for k, v in spec.environment.items()],
        "labels": experiment_labels(spec.experiment, **{SPACE_KEY: spec.space,
                                                         ROLE_KEY: spec.kind}),
        "container_labels": experiment_labels(spec.experiment, **{SPACE_KEY: spec.space,
                                                                   ROLE_KEY: spec.kind}),
        "networks": list(spec.networks),
        "constraints": [f"node.hostname=={node}"],
        "restart_policy": docker.types.RestartPolicy(condition="none"),
        "endpoint_spec": docker.types.EndpointSpec(mode="dnsrr"),
        "resources": docker.types.Resources(cpu_limit=int(spec.limits.cpus * 1e9),
                                            mem_limit=spec.limits.memory_mb * 2**20),
        "cap_drop": ["ALL"],
        "init": True,
    }


def agent_service_options(experiment: str, image: str, environment: Mapping[str, str],
                          node_socket: str = NODE_SOCKET) -> dict[str, Any]:
    """The experiment's agent, on every node: host network, the namespaces' capabilities."""
    labels = experiment_labels(experiment, **{ROLE_KEY: "agent"})
    return {
        "image": image,
        "name": f"rune-{experiment}-agent",
        "args": ["agent"],
        "env": [f"{k}={v}" for k, v in environment.items()]
               + ["RUNE_NODE={{.Node.Hostname}}", f"{TASK_ENV}={{{{.Task.ID}}}}"],
        "labels": labels,
        "container_labels": labels,
        "mode": docker.types.ServiceMode("global"),
        "networks": ["host"],
        "restart_policy": docker.types.RestartPolicy(condition="none"),
        "cap_add": ["NET_ADMIN", "SYS_ADMIN", "SYS_PTRACE"],
        "mounts": [docker.types.Mount(HOST_PROC, "/proc", type="bind", read_only=True),
                   docker.types.Mount(NODE_SOCKET, node_socket, type="bind")],
        "init": True,
    }


class Swarm:
    """The swarm operations of an experiment that spans nodes, on the manager's engine."""

    def __init__(self, client: docker.DockerClient, timeouts: Timeouts = TIMEOUTS) -> None:
        self.client = client
        self.timeouts = timeouts

    def create_overlay(self, experiment: str, name: str, role: str, subnet: IPv4Network,
                       mtu: int, internal: bool) -> str:
        ipam = docker.types.IPAMConfig(pool_configs=[
            docker.types.IPAMPool(subnet=str(subnet), gateway=gateway_of(subnet))])
        try:
            self.client.networks.create(
                name, driver="overlay", attachable=True, internal=internal, ipam=ipam,
                check_duplicate=True, scope="swarm",
                options={"com.docker.network.driver.mtu": str(mtu)},
                labels=experiment_labels(experiment, **{ROLE_KEY: role}))
        except docker.errors.APIError as e:
            if "overlap" in str(e.explanation or e):
                raise SubnetInUse(f"{subnet} for {name}: {e.explanation}") from e
            raise
        return name

    def deploy_agents(self, experiment: str, image: str, environment: Mapping[str, str],
                      node_socket: str) -> str:
        options = agent_service_options(experiment, image, environment, node_socket)
        self.client.services.create(**options)
        return str(options["name"])

    def run_space(self, spec: SpaceSpec, node: str) -> str:
        options = space_service_options(spec, node)
        self.client.services.create(**options)
        return str(options["name"])

    def tasks(self, services: Sequence[str]) -> dict[str, Task]:
        """The newest task of each one-replica service that has one, in one request."""
        newest: dict[str, dict] = {}
        wanted = set(services)  # the name filter matches prefixes too
        by_id = {s.id: s.name for s in self.client.services.list(filters={"name": list(services)})
                 if s.name in wanted}
        if not by_id:  # an empty filter would match every task of the swarm
            return {}
        for t in self.client.api.tasks(filters={"service": list(by_id)}):
            name = by_id.get(t.get("ServiceID", ""))
            if name is not None and t.get("CreatedAt", "") >= newest.get(name, {}).get(
                    "CreatedAt", ""):
                newest[name] = t
        return {name: _task(t) for name, t in newest.items()}

    def wait_running(self, services: Sequence[str],
                     timeout_s: float | None = None) -> dict[str, Task]:
        """Every service's task once it runs; a task that fails or is refused is an error."""
        timeout_s = self.timeouts.swarm.task_start_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        wanted = set(services)
        while True:
            tasks = self.tasks(services)
            for service, task in tasks.items():
                if task.state in ENDED:
                    raise RuntimeError(f"service {service}: task {task.state}: {task.error}")
            running = {s: t for s, t in tasks.items() if t.state == "running" and t.pid > 0}
            if running.keys() == wanted:
                return running
            if time.monotonic() > deadline:
                missing = sorted(wanted - running.keys())
                states = Counter(tasks[s].state if s in tasks else "no task" for s in missing)
                hint = ("; a task stays 'preparing' while its node tries to pull the image: "
                        "without a registry, set DOCKER_SERVICE_PREFER_OFFLINE_IMAGE=1 in each "
                        "node's dockerd environment (docs/multihost.md)"
                        if "preparing" in states else "")
                raise TimeoutError(
                    f"{len(missing)} space services not running after {timeout_s:g} s ("
                    + ", ".join(f"{n} {state}" for state, n in states.most_common())
                    + f"): {', '.join(missing[:5])}{hint}")
            time.sleep(0.5)

    def wait_tasks_ended(self, service: str, nodes: set[str],
                         timeout_s: float | None = None) -> list[str]:
        """Until the task of ``service`` on each of ``nodes`` (host names) has ended, as its
        node reports it: an agent that removed its own container ends so. Returns the nodes
        whose task had not."""
        deadline = time.monotonic() + (self.timeouts.swarm.tasks_end_s if timeout_s is None
                                       else timeout_s)
        try:
            names = self.node_hostnames()  # the nodes stay what they were while the run ends
        except docker.errors.APIError:
            return []
        while True:
            try:
                tasks = self.client.api.tasks(filters={"service": service})
            except docker.errors.APIError:
                return []
            running = sorted({names.get(t.get("NodeID", ""), "") for t in tasks
                              if t.get("Status", {}).get("State") not in ENDED} & nodes)
            if not running or time.monotonic() > deadline:
                return running
            time.sleep(0.2)

    def node_hostnames(self) -> dict[str, str]:
        """Node id → host name."""
        return {n.id: n.attrs["Description"]["Hostname"] for n in self.client.nodes.list()}

    def remove_services(self, experiment: str | None, done: Removed,
                        progress: Progress = lambda what, i, n: None) -> None:
        """The experiment's services (every one of ours without ``experiment``), and their
        tasks gone from every node: before the overlays, which are free once they are."""
        try:
            services = self.client.services.list(filters=selector(experiment))
        except docker.errors.APIError:  # not a swarm manager: there are none
            return
        for i, service in enumerate(services, start=1):
            try:
                ignore_gone(service.remove)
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
        deadline = time.monotonic() + self.timeouts.swarm.tasks_end_s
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


def _task(t: Mapping[str, Any]) -> Task:
    status = t.get("Status", {})
    container = status.get("ContainerStatus") or {}
    addresses = {}
    for attachment in t.get("NetworksAttachments") or []:
        name = attachment["Network"]["Spec"]["Name"]
        if attachment.get("Addresses"):
            addresses[name] = attachment["Addresses"][0].split("/")[0]
    return Task(status.get("State", ""), t.get("NodeID", ""), container.get("ContainerID", ""),
                int(container.get("PID") or 0), addresses, status.get("Err", ""))


def stack_document(specs: Sequence[SpaceSpec], placement: Mapping[str, str],
                   networks: Mapping[str, tuple[str, IPv4Network, bool]], mtu: int,
                   agent_image: str, node_socket: str, experiment: str) -> dict[str, Any]:
    """The stack file of the same services (``docker stack deploy -c FILE NAME``): the spaces,
    the agent and the overlays; the tokens are per run and left out."""
    services: dict[str, Any] = {}
    for spec in specs:
        labels = experiment_labels(experiment, **{SPACE_KEY: spec.space, ROLE_KEY: spec.kind})
        services[spec.space] = {
            **network_role_options(spec),
            "image": spec.image, "hostname": spec.space, "init": True, "cap_drop": ["ALL"],
            "environment": {k: v for k, v in spec.environment.items()
                            if k != "RUNE_SPACE_TOKEN"},
            "networks": list(spec.networks), "labels": labels,
            "deploy": {"replicas": 1, "endpoint_mode": "dnsrr", "labels": labels,
                       "placement": {"constraints": [f"node.hostname=={placement[spec.space]}"]},
                       "restart_policy": {"condition": "none"},
                       "resources": {"limits": {"cpus": str(spec.limits.cpus),
                                                "memory": f"{spec.limits.memory_mb}M"}}},
        }
    agent_labels = experiment_labels(experiment, **{ROLE_KEY: "agent"})
    services["agent"] = {
        "image": agent_image, "command": ["agent"], "init": True,
        "cap_add": ["NET_ADMIN", "SYS_ADMIN", "SYS_PTRACE"],
        "environment": {"RUNE_NODE": "{{.Node.Hostname}}", "RUNE_EXPERIMENT": experiment},
        "volumes": [f"/proc:{HOST_PROC}:ro", f"{node_socket}:{NODE_SOCKET}"],
        "networks": ["hostnet"], "labels": agent_labels,
        "deploy": {"mode": "global", "restart_policy": {"condition": "none"},
                   "labels": agent_labels},
    }
    nets: dict[str, Any] = {"hostnet": {"external": True, "name": "host"}}
    for name, (role, subnet, internal) in networks.items():
        nets[name] = {"name": name, "driver": "overlay", "attachable": True,
                      "internal": internal, "driver_opts": {"com.docker.network.driver.mtu":
                                                            str(mtu)},
                      "ipam": {"config": [{"subnet": str(subnet)}]},
                      "labels": experiment_labels(experiment, **{ROLE_KEY: role})}
    return {"version": "3.8", "services": services, "networks": nets}
