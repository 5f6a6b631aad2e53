"""Bring-up of one experiment on the engine: two networks, one container per SPACE.

The plan is computed first, as plain data (:func:`plan_spaces`), then carried out by
:class:`BringUp`, which records every resource it makes so that a failure half-way removes
exactly those (and the labels catch anything a crash leaves). It also writes the compose file
that describes the same containers, so a user can read and reuse what was started.
"""

from __future__ import annotations

import dataclasses
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Collection, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from ipaddress import IPv4Network
from pathlib import Path

import yaml

from rune_master.definitions import Experiment
from rune_master.definitions.modules import ROBOT_KINDS
from rune_master.site import shared_runtime
from rune_master.site.containers import Runtime
from rune_master.site.labels import ROLE_KEY, SPACE_KEY, experiment_labels
from rune_master.site.resources import (
    DEFAULT_LIMITS,
    Leftover,
    Limits,
    Progress,
    SpaceSpec,
    space_create_options,
)
from rune_master.site.subnets import SubnetInUse, pick_subnets
from runespace.logs import SPACE_LOG_DIR
from runespace.messages import GPSD_PORT, POSITION_PORT
from runespace.protocol import SpaceAddress
from runespace.startup import PROFILE_ENV

#: Spaces created and started at once. Docker 20.10 on two cores takes about a second per
#: container one at a time, much of it waiting on its own locks and the storage driver; a few
#: requests in flight overlap that wait (docs/performance.md has the measurements).
BRINGUP_CONCURRENCY = 4

#: Tries at a pair of free blocks: another master may take the same block between our look at
#: what is in use and the engine's create.
SUBNET_TRIES = 5


@dataclass(frozen=True)
class Networks:
    management: str
    experiment: str


def network_names(experiment_id: str) -> Networks:
    return Networks(f"rune-{experiment_id}-management", f"rune-{experiment_id}-experiment")


def plan_spaces(exp: Experiment, experiment_id: str, tag: str, nets: Networks,
                master_url: str | Callable[[str], str], tokens: Mapping[str, str],
                limits: Mapping[str, Limits] | None = None,
                profile: Collection[str] = (),
                image_id: Callable[[str], str] | None = None) -> list[SpaceSpec]:
    """One container spec per SPACE: robots join both networks, others management only.
    ``master_url`` is where the spaces reach the barrier (one for all, or per space: its
    node's agent); ``limits`` per space kind replace :data:`DEFAULT_LIMITS` for those kinds;
    the spaces named in ``profile`` run their step loop under cProfile (``RUNE_PROFILE``);
    ``image_id`` is the engine's id of an image: the spaces of an image that more than one
    runs mount its kept runtime (:mod:`rune_master.site.shared_runtime`; without it, each reads
    its own image's)."""
    url_of = master_url if callable(master_url) else (lambda space: master_url)
    by_kind = {**DEFAULT_LIMITS, **(limits or {})}
    images = Counter(_image_of(space.image, tag) for space in exp.definition.spaces)
    # one space has nothing to share its runtime with
    runtime_ids = {image: image_id(image) for image, n in images.items()
                   if n > 1 and image_id is not None}
    specs = []
    network = exp.scenario.network
    for space in exp.definition.spaces:
        networks = [nets.management]
        if space.kind in ROBOT_KINDS:
            networks.append(nets.experiment)
        image = _image_of(space.image, tag)
        command = None
        if space.kind == "free":
            # an unmodified program: no token, no barrier; where it is, from the Map Manager
            # (free_environment, once the Map Manager has its address), and what the scenario adds
            free = exp.scenario.robot(space.name).free
            assert free is not None
            env = {"RUNE_SPACE": space.name, "RUNE_EXPERIMENT": experiment_id,
                   **dict(free.environment)}
            command = free.command
        else:
            env = {"RUNE_MASTER_URL": url_of(space.name), "RUNE_SPACE": space.name,
                   "RUNE_SPACE_TOKEN": tokens[space.name], "RUNE_EXPERIMENT": experiment_id}
        if space.name in profile:
            env[PROFILE_ENV] = "1"
        specs.append(SpaceSpec(experiment=experiment_id, space=space.name, kind=space.kind,
                               image=image, networks=networks, environment=env,
                               command=command, limits=by_kind.get(space.kind, Limits()),
                               forwarding=space.name in network.forwarding,
                               ipv6=space.kind in ROBOT_KINDS and network.per_receiver,
                               runtime_id=runtime_ids.get(image, "")))
    return specs


def free_environment(map_manager: SpaceAddress) -> dict[str, str]:
    """What a free-running space is told of where it is (docs/spaces.md): the Map Manager's
    position endpoint (JSON over HTTP; also where a steered space posts its velocity or
    waypoints) and its gpsd (NMEA), both on the management network."""
    ip = map_manager.management_ip
    return {"RUNE_MAP_MANAGER_IP": ip,
            "RUNE_POSITION_URL": f"http://{ip}:{POSITION_PORT}/v1/position",
            "RUNE_GPSD": f"{ip}:{GPSD_PORT}"}


#: How long bring-up waits for the Map Manager's position endpoints before it starts the
#: free-running spaces (its process opens them first thing).
POSITION_WAIT_S = 60.0


def wait_listening(ip: str, ports: Sequence[int], timeout_s: float) -> None:
    """Until each of ``ports`` at ``ip`` takes a TCP connection; RuntimeError after
    ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    for port in ports:
        while True:
            try:
                socket.create_connection((ip, port), timeout=1.0).close()
                break
            except OSError as exc:
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"the Map Manager's position endpoint {ip}:{port} did not answer "
                        f"within {timeout_s:g} s ({exc}): the free-running spaces were not "
                        "started") from None
                time.sleep(0.1)


def _image_of(image: str, tag: str) -> str:
    return image if ":" in image else f"{image}:{tag}"


def compose_document(specs: list[SpaceSpec], nets: Networks, experiment_id: str) -> dict:
    """The compose-file equivalent of the containers (tokens left out: they are per run)."""
    services = {}
    for spec in specs:
        opts = space_create_options(spec)
        env = {k: v for k, v in spec.environment.items() if k != "RUNE_SPACE_TOKEN"}
        services[spec.space] = {
            "image": spec.image, "container_name": spec.container_name,
            "volumes": [f"{spec.log_volume}:{SPACE_LOG_DIR}",
                        *(f"{v}:{path}:ro" for path, v in spec.shared_runtime.items())],
            "hostname": spec.space, "environment": env, "labels": opts["labels"],
            "networks": list(spec.networks), "privileged": False, "cap_drop": ["ALL"],
            "security_opt": ["no-new-privileges"], "init": True,
            **({"cap_add": opts["cap_add"]} if "cap_add" in opts else {}),
            **({"sysctls": opts["sysctls"]} if "sysctls" in opts else {}),
            "cpus": spec.limits.cpus, "cpu_shares": spec.limits.cpu_shares,
            "mem_limit": f"{spec.limits.memory_mb}m", "pids_limit": spec.limits.pids,
        }
    networks = {name: {"name": name, "internal": True,
                       "labels": experiment_labels(experiment_id, **{ROLE_KEY: role})}
                for name, role in ((nets.management, "management"),
                                   (nets.experiment, "experiment"))}
    volumes = {spec.log_volume: {"name": spec.log_volume, "labels": experiment_labels(
        experiment_id, **{SPACE_KEY: spec.space, ROLE_KEY: "logs"})} for spec in specs}
    # compose fills each of these from the image of the first container that mounts it; they
    # are kept from run to run, as the master keeps them
    volumes |= {v: {"name": v, "labels": shared_runtime.labels(spec.image, spec.runtime_id)}
                for spec in specs for v in spec.shared_runtime.values()}
    return {"version": "2.4", "services": services, "networks": networks, "volumes": volumes}


def write_compose(doc: dict, folder: Path, experiment_id: str,
                  file: str = "docker-compose.yml") -> Path:
    """The compose (or, across nodes, stack) file of an experiment, for a user to read."""
    path = folder / experiment_id / file
    path.parent.mkdir(parents=True, exist_ok=True)
    header = ("# Written by the rune master for experiment " + experiment_id + ".\n"
              "# The same containers it started; tokens are per run and not written here.\n")
    path.write_text(header + yaml.safe_dump(doc, sort_keys=False))
    return path


@dataclass
class BringUp:
    """Carry out a plan on a runtime; ``undo()`` removes everything of the experiment."""

    runtime: Runtime
    experiment_id: str
    made: list[str] = field(default_factory=list)
    spaces_made: list[str] = field(default_factory=list)
    #: set once a space's start has failed (and no later space will begin): the moment the
    #: starts in flight are let finish, which a test can wait for
    start_failed: threading.Event = field(default_factory=threading.Event)
    #: (address, ports, timeout_s): returns once each port takes a connection, else raises
    wait_listening: Callable[[str, Sequence[int], float], None] = field(
        default=lambda ip, ports, timeout_s: wait_listening(ip, ports, timeout_s))

    def networks(self, nets: Networks,
                 create: Callable[[str, str, str, IPv4Network], str] | None = None) -> None:
        """Both networks, each on a block of its own (:mod:`rune_master.site.subnets`); ``create``
        (experiment, name, role, subnet) makes one, by default the runtime's bridge."""
        make = create or self.runtime.create_network
        roles = ((nets.management, "management"), (nets.experiment, "experiment"))
        for attempt in range(SUBNET_TRIES):
            used = self.runtime.used_subnets()
            blocks = pick_subnets(self.experiment_id, len(roles), used)
            try:
                for (name, role), block in zip(roles, blocks, strict=True):
                    if f"network {name}" in self.made:
                        continue
                    make(self.experiment_id, name, role, block)
                    self.made.append(f"network {name}")
                return
            except SubnetInUse:
                if attempt == SUBNET_TRIES - 1:
                    raise

    def spaces(self, specs: list[SpaceSpec], progress: Progress,
               check: Callable[[], None] = lambda: None,
               concurrency: int = BRINGUP_CONCURRENCY) -> dict[str, SpaceAddress]:
        """Start every space, ``concurrency`` at a time; returns where each can be reached (in
        plan order). ``check`` runs before each one and may raise to end bring-up there (a stop
        asked for meanwhile). The first failure ends it: no space is started after it, those
        in flight are let finish (``undo`` then removes them with the rest)."""
        directory: dict[str, SpaceAddress] = {}
        lock = threading.Lock()
        errors: list[BaseException] = []  # the first is raised

        def start(spec: SpaceSpec) -> None:
            if errors:
                return
            try:
                check()
                with lock:
                    self.spaces_made.append(spec.space)
                self.runtime.run_space(spec)
                with lock:
                    self.made.append(f"container {spec.container_name}")
                ips = self.runtime.addresses(spec.container_name)
            except BaseException as e:
                with lock:
                    errors.append(e)
                self.start_failed.set()
                return
            address = SpaceAddress(
                name=spec.space, kind=spec.kind, management_ip=ips[spec.networks[0]],
                experiment_ip=ips.get(spec.networks[1]) if len(spec.networks) > 1 else None)
            with lock:
                directory[spec.space] = address
                progress("containers", len(directory), len(specs))

        # the free-running spaces last: what they are told (free_environment) holds the Map
        # Manager's address, which only its start gives
        stepped = [spec for spec in specs if spec.kind != "free"]
        free = [spec for spec in specs if spec.kind == "free"]
        with ThreadPoolExecutor(max(1, concurrency), thread_name_prefix="bringup") as pool:
            list(pool.map(start, stepped))
            manager = next((a for a in directory.values() if a.kind == "map_manager"), None)
            if free and not errors and manager is not None:
                # and once it answers there: a program may ask where it is as it starts
                self.wait_listening(manager.management_ip, (POSITION_PORT, GPSD_PORT),
                                    POSITION_WAIT_S)
                told = free_environment(manager)
                list(pool.map(start, [dataclasses.replace(
                    spec, environment={**spec.environment, **told}) for spec in free]))
        if errors:
            raise errors[0]
        return {spec.space: directory[spec.space] for spec in specs}

    def undo(self, progress: Progress | None = None) -> list[Leftover]:
        """Remove everything labelled with the experiment; returns what could not be."""
        left = self.runtime.remove(self.experiment_id, progress).left
        self.made.clear()
        return left

