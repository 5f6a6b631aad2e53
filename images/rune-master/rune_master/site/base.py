"""The seam between a run and where its spaces run: the :class:`Site` interface.

A run (:class:`rune_master.run.lifecycle.ExperimentRun`) asks a site for everything that
touches containers, networks and namespaces, in the same order whatever the site is:

``bring_up`` → ``begin`` → ``shape`` every step (``control`` for a fault) → ``end`` →
``close_shaping`` → ``stop_spaces`` → ``collect_logs`` → ``teardown``

:class:`SitePlan` is what a site needs of the run: the experiment, its tokens and barrier, and
the run's calls for progress, events and a stop asked for during bring-up. Two sites implement
the interface: :class:`~rune_master.site.engine_site.EngineSite` (one Docker engine) and
:class:`~rune_master.site.swarm.site.SwarmSite` (a Docker Swarm, one agent per node);
:func:`rune_master.site.sites.site_for` says which an experiment gets.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from channel.capture.capture import Capture
from channel.deltaq import DeltaQMatrix
from channel.netns import Netns
from rune_master.defaults import COMPOSE_DIR, SPACE_PORT, TIMEOUTS, Timeouts
from rune_master.definitions import Experiment
from rune_master.site.bringup import BRINGUP_CONCURRENCY
from rune_master.site.containers import Runtime
from rune_master.site.node import SpaceOnNode
from rune_master.site.resources import Leftover, Progress
from rune_master.step.barrier import StepBarrier
from runespace.messages import GPSD_PORT, POSITION_PORT
from runespace.protocol import SpaceAddress, SpaceConfig
from runespace.scenario import Capture as CaptureSpec

#: Serve the space endpoint on (address, port); returns the listening server once it is bound.
ServeSpaces = Callable[[str, int], Awaitable[Any]]
Publish = Callable[[dict], None]


def _nothing(*args: object) -> None:
    return None


@dataclass(frozen=True)
class SitePlan:
    """One experiment as a site brings it up: what runs, and the run's calls."""

    experiment_id: str
    experiment: Experiment
    image_tag: str
    tokens: Mapping[str, str]  # space → its own token for the space endpoint
    barrier: StepBarrier
    #: each robot's robot peers on the experiment network (the ΔQ table's, from the CONDUITs)
    peers: Mapping[str, Sequence[str]]
    #: a space's configuration, once the directory of every space's addresses is known
    config: Callable[[str, Mapping[str, SpaceAddress]], SpaceConfig]
    serve_spaces: ServeSpaces  # the master's own space endpoint (one engine)
    logs: Path  # where each space's logs are copied (``<results>/logs/<id>/``)
    shaper_backend: str = "auto"
    profile: Collection[str] = ()
    bringup_concurrency: int = BRINGUP_CONCURRENCY
    compose_dir: Path = COMPOSE_DIR
    #: each node's engine socket, for its agent (a swarm template: ``{{.Node.Hostname}}``)
    node_socket: str = "/var/run/docker.sock"
    space_port: int = SPACE_PORT
    timeouts: Timeouts = TIMEOUTS
    progress: Progress = _nothing
    publish: Publish = _nothing
    #: called between the steps of bring-up (from its threads too): raises to end it there
    check_stop: Callable[[], None] = _nothing
    #: where the captured robots' taps go, and which robots and taps (none: no capture)
    capture: Capture | None = None
    capture_spec: CaptureSpec | None = None
    #: a free-running space's program exited during the run: (space, exit status, when, as
    #: the engine says); called from the site's own thread
    free_exited: Callable[[str, int, str], None] = _nothing
    robots: tuple[str, ...] = field(init=False)
    free: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "robots",
                           tuple(s.name for s in self.experiment.definition.robots))
        object.__setattr__(self, "free",
                           tuple(s.name for s in self.experiment.definition.free_running))

    def on_node(self, directory: Mapping[str, SpaceAddress], space: str,
                netns: Netns | None) -> SpaceOnNode:
        """``space`` as its node's work needs it: its addresses, where its CONDUITs let it send
        on the management network, and its robot peers' experiment addresses."""
        address = directory[space]
        robots = set(self.robots)
        return SpaceOnNode(
            name=space, netns=netns,  # type: ignore[arg-type]  # None: its agent finds it
            management_ip=address.management_ip, experiment_ip=address.experiment_ip,
            # a free-running program talks over the experiment network only (shaped): on the
            # management network it reaches the Map Manager's position endpoints, nothing else
            may_send_to=() if space in self.free else tuple(
                directory[p].management_ip for p in self.experiment.definition.peers(space)),
            peers={p: ip for p in self.peers.get(space, ())
                   if p in robots and (ip := directory[p].experiment_ip)},
            forwarding=space in self.experiment.scenario.network.forwarding,
            services=self._services(directory) if space in robots else ())

    def _services(self, directory: Mapping[str, SpaceAddress]) -> tuple[tuple[str, int], ...]:
        """The Map Manager's position endpoint and gpsd, which every robot may ask."""
        mm = next((a for a in directory.values() if a.kind == "map_manager"), None)
        return () if mm is None else ((mm.management_ip, POSITION_PORT),
                                      (mm.management_ip, GPSD_PORT))


class Site(Protocol):
    """Where an experiment's spaces run (see the module's docstring for the order)."""

    #: the shaper backend the site's kernel(s) chose, once prepared (``a+b`` across nodes)
    backend: str | None
    #: the compose (one engine) or stack (swarm) file of what it started
    compose_file: Path | None

    async def bring_up(self, plan: SitePlan) -> dict[str, SpaceAddress]:
        """Networks, a container per space, their namespaces prepared (CONDUIT tables, the
        shaper); every space's addresses, in the definition's order."""
        ...

    def started(self) -> set[str]:
        """The spaces bring-up made a container for (all of them once it is through)."""
        ...

    def begin(self) -> None:
        """Barrier 0 is released: every space has started (its counters start now)."""
        ...

    async def shape(self, matrix: DeltaQMatrix, live: set[str]) -> int:
        """One step's ΔQ into the shaper(s); robots no longer ``live`` are detached first.
        Returns how many pairs changed."""
        ...

    async def control(self, op: str, space: str) -> None:
        """A fault on one space's container: ``kill``, ``pause`` or ``unpause``."""
        ...

    async def end(self, steps: int) -> None:
        """The stepping is over (before any space is stopped)."""
        ...

    def stamp(self, step: int, t: float) -> None:
        """Step ``step`` (emulated ``t``) is in force: captures taken elsewhere (a swarm's
        nodes) stamp their packets with it; the plan's own capture is stamped by the run."""
        ...

    async def close_capture(self) -> None:
        """Every packet captured elsewhere is in the plan's capture when this returns."""
        ...

    async def close_shaping(self) -> list[Leftover]:
        """The shaper lets go of its side; what it made in the namespaces goes with them."""
        ...

    async def stop_spaces(self, why: str) -> None:
        """Every space told to stop and gone, one at a time."""
        ...

    async def collect_logs(self) -> dict[str, str]:
        """Every started space's logs into the plan's ``logs`` folder; the spaces whose log
        could not be had, with why."""
        ...

    async def teardown(self) -> list[Leftover]:
        """Everything of the experiment removed; what could not be."""
        ...

    def report(self) -> dict[str, Any]:
        """What the site adds to ``run.json`` (``placement``, ``nodes_lost``, ``agents``,
        ``usage``)."""
        ...


class SiteBase:
    """What every site keeps: its engine (the swarm's manager, for a swarm), the backend and
    the compose file it made, and the plan it was brought up with."""

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime
        self.backend: str | None = None
        self.compose_file: Path | None = None
        self._plan: SitePlan | None = None

    @property
    def plan(self) -> SitePlan:
        assert self._plan is not None, "bring_up first"
        return self._plan

    def stamp(self, step: int, t: float) -> None:
        """One engine: its taps are the plan's capture's own, which the run stamps."""

    async def close_capture(self) -> None:
        """One engine: nothing is captured elsewhere."""
