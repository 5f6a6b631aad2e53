"""One experiment's life: created → starting → running ⇄ paused → stopping → stopped | failed.

:class:`ExperimentRun` ties the parts together and owns no idea of its own: bring-up
(:mod:`.bringup`), the barrier (:mod:`.barrier`), the ΔQ table (:mod:`.deltaq_table`), the shaper
(:mod:`channel.shaper`) and the step loop (:mod:`.engine`). The space endpoint it serves is bound
to the experiment's management network only, and every space authenticates with its own token.

Every run ends the same way, whether it finished, was stopped, or failed anywhere in bring-up or
stepping (:meth:`ExperimentRun.start`): the spaces are told to stop, their logs are collected,
the shaper and every container and network are removed, and ``run.json`` (with the reason and
what teardown left) and the summary are written into the run's results folder. A failure is
never swallowed: the state becomes ``failed`` with a one-line reason, the traceback goes to the
master's log, and an ``error`` event is published.
"""

from __future__ import annotations

import asyncio
import io
import json
import os
import platform
import secrets
import tarfile
import time
import traceback
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from channel.deltaq import DeltaQMatrix
from channel.shaper import Shaper, neighbours
from rune_master.defaults import COMPOSE_DIR, SPACE_PORT
from rune_master.definitions import Experiment
from rune_master.run.memory import MemoryWatch
from rune_master.site.bringup import (
    BRINGUP_CONCURRENCY,
    BringUp,
    compose_document,
    network_names,
    plan_spaces,
)
from rune_master.site.containers import Leftover, Runtime, container_name
from rune_master.site.logcopy import LogCopy
from rune_master.site.node import Detach, NodeWork, SpaceOnNode, stop_one_at_a_time
from rune_master.site.placement import Placement, place
from rune_master.site.usage import SpacesUsage
from rune_master.step.barrier import StepBarrier
from rune_master.step.clock import StepClock
from rune_master.step.deltaq import DeltaQTable, wlan_model
from rune_master.step.engine import StepEngine
from rune_master.step.faults import JOURNAL, FaultInjector
from rune_master.tokens import matches
from rune_master.view.live import LiveView
from runespace.logs import SPACE_LOG_DIR
from runespace.protocol import SpaceAddress, SpaceConfig

STATES = ("created", "starting", "running", "paused", "stopping", "stopped", "failed")


if TYPE_CHECKING:
    from rune_master.site.swarm.cluster import Cluster

#: Serve the space endpoint on (address, port); returns the listening server once it is bound.
ServeSpaces = Callable[[str, int], Awaitable[asyncio.AbstractServer]]


@dataclass
class RunSettings:
    image_tag: str
    mode: str
    results_dir: Path  # this run's folder: run.json, scenario.json, logs/<id>/, summary, plots
    space_port: int = SPACE_PORT
    barrier_timeout_s: float = 10.0
    # barrier 0 waits for every space to start (imports, config, sockets): on a loaded 2-core
    # host 100 Python processes take minutes, so it grows with the number of spaces
    first_barrier_timeout_s: float = 120.0
    first_barrier_per_space_s: float = 1.0
    shaper_backend: str = "auto"
    bringup_concurrency: int = BRINGUP_CONCURRENCY  # spaces started at once (one engine)
    profile: tuple[str, ...] = ()  # spaces whose step loop runs under cProfile
    compose_dir: Path = COMPOSE_DIR
    write_summary: bool = True  # summary.json and the plots, once the run is over
    #: each node's engine socket, for its agent (a swarm template: ``{{.Node.Hostname}}``)
    node_socket: str = field(default_factory=lambda: os.environ.get(
        "RUNE_NODE_SOCKET", "/var/run/docker.sock"))


@dataclass
class EventLog:
    """Every event of a run, kept for the log tarball and fanned out to live subscribers."""

    events: list[dict] = field(default_factory=list)
    subscribers: set[asyncio.Queue] = field(default_factory=set)

    def publish(self, event: dict) -> None:
        event = {"time": time.time(), **event}
        self.events.append(event)
        for queue in list(self.subscribers):
            queue.put_nowait(event)


class ExperimentRun:
    def __init__(self, experiment_id: str, experiment: Experiment, runtime: Runtime,
                 shaper_factory: Callable[[str], Shaper], settings: RunSettings,
                 placement: Placement | None = None) -> None:
        self.id = experiment_id
        self.placement = placement  # each space's node (all local unless it spans a swarm)
        self.experiment = experiment
        self.runtime = runtime
        self.shaper_factory = shaper_factory
        self.settings = settings
        self.state = "created"
        self.why: str | None = None
        self.log = EventLog()
        self.tokens = {s.name: secrets.token_urlsafe(24) for s in experiment.definition.spaces}
        self.directory: dict[str, SpaceAddress] = {}
        self.ready = asyncio.Event()
        self.leftovers: list[Leftover] = []  # what teardown could not remove
        self.barrier = StepBarrier(experiment.definition.names)
        scenario = experiment.scenario
        self.robots = [s.name for s in experiment.definition.robots]
        conduits = {r: experiment.definition.peers(r) for r in self.robots}
        self.deltaq = DeltaQTable(wlan_model(scenario, self.robots), self.robots, conduits,
                               np.random.default_rng(scenario.seed))
        self.clock = StepClock(scenario.step_ms / 1000.0, settings.mode)
        self.faults = FaultInjector(
            experiment.faults, self.barrier, self.deltaq, self._container_fault,
            self.clock.step_s, spaces=experiment.definition.names, robots=self.robots,
            map_manager=experiment.map_manager.name, journal=settings.results_dir / JOURNAL,
            publish=self.log.publish)
        self.view = LiveView(scenario)  # what the pages at …/view draw, step by step
        self.shaper: Shaper | None = None
        self.shaper_backend: str | None = None
        self.node_work: NodeWork | None = None  # the namespaces' work, here on one host
        self.cluster: Cluster | None = None  # the agents, when the experiment spans nodes
        self.engine: StepEngine | None = None
        self._bringup = BringUp(runtime, experiment_id)
        self.compose_file: Path | None = None
        self.started: float | None = None
        self.ended: float | None = None
        self.teardown_s: float | None = None
        self.results_error: str | None = None
        self.logs_missing: dict[str, str] = {}  # space → why its log could not be had
        self.finish_errors: list[str] = []  # what went wrong while finishing (logs, teardown)
        self._memory: MemoryWatch | None = None
        self.usage: SpacesUsage | None = None  # the spaces' cgroup counters (one host)
        self._server: asyncio.AbstractServer | None = None
        self._stop_request: str | None = None  # a stop asked for during bring-up
        self._outcome: tuple[str, str] | None = None  # how it ended, once it has
        self._log_copy: LogCopy | None = None  # the spaces' logs, copied as they stop

    # -- what a space asks ------------------------------------------------------------------
    def space_of_token(self, token: str) -> str | None:
        for name, t in self.tokens.items():
            if matches(token, t):
                return name
        return None

    def config_for(self, space: str) -> SpaceConfig:
        kind = self.experiment.definition.space(space).kind
        return SpaceConfig(experiment=self.id, space=space, kind=kind,
                           step_s=self.clock.step_s, directory=list(self.directory.values()),
                           scenario=self.experiment.scenario.to_json())

    # -- lifecycle --------------------------------------------------------------------------
    async def start(self, serve_spaces: ServeSpaces) -> None:
        """Bring everything up and step until the end; then, however it ended, finish.

        Never raises for a failure of the run itself: that is the state ``failed`` and its
        reason. Cancelling the task finishes the run too (and is then passed on).
        """
        self.started = time.time()
        self._memory = MemoryWatch()
        self._memory.start()
        cancelled = False
        try:
            self._set("starting")
            self._write_run_files()
            await self._bring_up(serve_spaces)
            self._set("running")
            assert self.engine is not None
            why = await self.engine.run()
            outcome = "failed" if self.engine.status.failed else "stopped"
        except _StopRequested as stop:
            outcome, why = "stopped", str(stop)
        except asyncio.CancelledError:
            cancelled = True
            outcome, why = "failed", self._failed("cancelled", None)
        except Exception as e:
            outcome, why = "failed", self._failed(self._phase(), e)
        await self._finish(outcome, why)
        if cancelled:
            raise asyncio.CancelledError

    async def _bring_up(self, serve_spaces: ServeSpaces) -> None:
        if self.placement is None:
            nodes, local, _ = await asyncio.to_thread(self.runtime.nodes)
            self.placement = place(self.experiment.definition, nodes, local)
        if self.placement.spans_nodes:
            await self._bring_up_across_nodes()
        else:
            await self._bring_up_here(serve_spaces)
        self._check_stop()
        self.ready.set()
        self.engine = StepEngine(
            barrier=self.barrier, clock=self.clock, deltaq=self.deltaq,
            shape=self._shape_step,
            map_manager=self.experiment.map_manager.name, robots=self.robots,
            barrier_timeout_s=self.settings.barrier_timeout_s,
            first_barrier_timeout_s=self.settings.first_barrier_timeout_s
            + self.settings.first_barrier_per_space_s * len(self.experiment.definition.spaces),
            time_limit_s=self.experiment.scenario.time_limit_s, publish=self.log.publish,
            stop_spaces_at_end=False, hook=self.faults, observe=self._observe)

    async def _bring_up_here(self, serve_spaces: ServeSpaces) -> None:
        """One engine: bridge networks, a container per space, their namespaces from here."""
        nets = network_names(self.id)
        await asyncio.to_thread(self._bringup.networks, nets)
        gateway = await asyncio.to_thread(self.runtime.gateway, nets.management)
        self._server = await serve_spaces(gateway, self.settings.space_port)
        url = f"http://{gateway}:{self.settings.space_port}"
        specs = await asyncio.to_thread(
            plan_spaces, self.experiment, self.id, self.settings.image_tag, nets, url,
            self.tokens, profile=self.settings.profile, image_id=self.runtime.image_id)
        self.compose_file = await asyncio.to_thread(
            self._write_compose, compose_document(specs, nets, self.id))
        self.directory = await asyncio.to_thread(self._bringup.spaces, specs, self._progress,
                                                 self._check_stop,
                                                 self.settings.bringup_concurrency)
        self._check_stop()
        await asyncio.to_thread(self._prepare_namespaces, gateway)

    async def _bring_up_across_nodes(self) -> None:
        """A swarm: agents, images, overlays, a service per space, its node's agent prepares
        its namespaces (:mod:`rune_master.site.swarm.cluster`)."""
        assert self.placement is not None
        from rune_master.site.swarm.cluster import Cluster
        from rune_master.site.swarm.services import Swarm, stack_document

        nodes, _, _ = await asyncio.to_thread(self.runtime.nodes)
        swarm = Swarm(self.runtime.client)  # type: ignore[attr-defined]
        self.cluster = Cluster(swarm, self.id, self.placement, nodes, self.robots,
                               self.barrier, self.log.publish)
        self.log.publish({"event": "placement", "nodes": {
            n: self.placement.spaces_on(n) for n in self.placement.nodes}})
        tag = self.settings.image_tag
        await self.cluster.start_agents(f"rune-master:{tag}", self.settings.node_socket)
        self._check_stop()
        nets = network_names(self.id)
        specs = plan_spaces(self.experiment, self.id, tag, nets, self.cluster.space_url,
                            self.tokens, profile=self.settings.profile)
        images = await asyncio.to_thread(
            lambda: {i: swarm.client.images.get(i).id for i in {s.image for s in specs}})
        await self.cluster.welcome(images, self._progress)
        mtu = self.cluster.mtu
        overlays: dict[str, tuple[str, object, bool]] = {}

        def overlay(experiment: str, name: str, role: str, subnet) -> str:
            overlays[name] = (role, subnet, role == "experiment")
            return swarm.create_overlay(experiment, name, role, subnet, mtu,
                                        internal=role == "experiment")

        await asyncio.to_thread(self._bringup.networks, nets, overlay)
        self.compose_file = await asyncio.to_thread(
            self._write_compose, stack_document(specs, self.placement.of, overlays, mtu,
                                                f"rune-master:{tag}",
                                                self.settings.node_socket, self.id),
            "stack.yml")
        self._check_stop()
        self._bringup.spaces_made += [s.space for s in specs]
        self.directory = await self.cluster.run_spaces(specs, self._progress)
        self._check_stop()
        spaces = {}
        for space in self.directory:
            on = self._on_node(space, netns=None)
            spaces[space] = {"name": space, "management_ip": on.management_ip,
                             "experiment_ip": on.experiment_ip,
                             "may_send_to": list(on.may_send_to), "peers": dict(on.peers),
                             "token": self.tokens[space],
                             "config": self.config_for(space).model_dump(mode="json")}
        self.shaper_backend = await self.cluster.prepare(spaces, self.settings.shaper_backend)
        self.log.publish({"event": "shaper", "backend": self.shaper_backend})

    def _phase(self) -> str:
        if self.engine is None:
            return "bring-up"
        return f"step {self.engine.status.step + 1}"

    def _failed(self, phase: str, error: BaseException | None) -> str:
        """The one-line reason of a failure; the traceback goes to the master's log."""
        why = phase if error is None else f"{phase}: {type(error).__name__}: {error}"
        event: dict = {"event": "error", "why": why}
        if error is not None:
            event["traceback"] = "".join(traceback.format_exception(error))
        self.log.publish(event)
        return why

    async def _finish(self, outcome: str, why: str) -> None:
        """Stop the spaces, collect their logs, tear down, write the results: every step is
        tried whatever the one before it did, and what fails is recorded, not raised."""
        self._set("stopping", why)
        await self._attempt("usage", self._read_usage)  # before any space is stopped
        # what a fault froze is thawed first: a frozen space could not take its Stop
        await self._attempt("faults", lambda: self.faults.close(why))
        # The shaper lets go of its side (sockets, the scheduler) while the spaces still wait;
        # what it made inside their namespaces goes with the containers. Then the spaces go,
        # one at a time.
        await self._attempt("shaper", self._close_shaping)
        await self._attempt("stop", lambda: self._stop_spaces(why))
        self.barrier.stop(why)
        if self._server is not None:
            self._server.close()
        await self._attempt("logs", self._collect_logs)
        lost = next((e for e in self.finish_errors if e.startswith("logs: ")), None)
        if lost is not None and outcome == "stopped":  # results without logs are no results
            outcome, why = "failed", f"{lost} (the run: {why})"
        if self.cluster is not None:
            self.cluster.disconnect()
        await self._attempt("teardown", lambda: asyncio.to_thread(self._teardown_sync))
        self.ended = time.time()
        self._outcome = (outcome, why)  # what run.json records; the state follows once written
        await asyncio.to_thread(self._write_run_files)
        if self.settings.write_summary:
            await asyncio.to_thread(self._write_summary)
        self._set(outcome, why)  # "stopped" or "failed": torn down, and everything on disk

    async def _read_usage(self) -> None:
        if self.usage is not None and self.engine is not None:
            await asyncio.to_thread(self.usage.stop, self.engine.status.step + 1)

    async def _attempt(self, what: str, step: Callable[[], Awaitable[None]]) -> None:
        """One step of finishing; a failure is recorded and the next step still runs."""
        try:
            await step()
        except Exception as e:
            problem = f"{what}: {type(e).__name__}: {e}"
            self.finish_errors.append(problem)
            if what in ("teardown", "shaper"):  # whatever it had not undone is still there
                self.leftovers.append(Leftover(what, self.id, problem))
            self.log.publish({"event": "error", "why": problem,
                              "traceback": traceback.format_exc()})

    async def _stop_spaces(self, why: str) -> None:
        """The spaces stop one at a time (``nodework.stop_one_at_a_time``), here or on every
        node."""
        if self.cluster is not None:
            await self.cluster.stop_spaces(why)
            return
        started = self._started()
        # each space's logs are copied out as soon as it has stopped, and its container
        # removed, while the next stops (the engine's removals off the end of the run)
        self._log_copy = LogCopy(self.logs_path, self._archive, then=lambda space:
                                 self.runtime.remove_stopped(container_name(self.id, space)))
        experiment = network_names(self.id).experiment
        await stop_one_at_a_time(
            [s for s in self.experiment.definition.names if s in started], self.robots,
            tell=lambda space: self.barrier.stop_space(space, why),
            wait_stopped=lambda space, timeout_s: self.runtime.wait_stopped(
                container_name(self.id, space), timeout_s),
            stopped=self._log_copy.copy, progress=self._progress,
            detach=Detach(self.barrier.waiting, lambda space: self.runtime.detach(
                container_name(self.id, space), experiment)))

    async def _close_shaping(self) -> None:
        """The shaper's state, here or on every node; what it could not undo is said."""
        if self.cluster is not None:
            problems = await self.cluster.close()
            name = self.shaper_backend or "shaper"
        elif self.node_work is not None:
            # the containers are removed next, and each namespace with its container
            problems = await asyncio.to_thread(self.node_work.close, True)
            name = self.node_work.shaper.name
        else:
            return
        self.node_work = None
        self.leftovers += [Leftover("shaper state", name, p) for p in problems]

    async def _collect_logs(self) -> None:
        if self.cluster is None:
            await asyncio.to_thread(self.collect_logs)
            return
        archives, missing = await self.cluster.collect_logs()
        await asyncio.to_thread(self.collect_logs, archives.get, missing)

    async def _container_fault(self, op: str, space: str) -> None:
        """A fault on one space's container (kill, pause, unpause), here or on its node."""
        if self.cluster is not None:
            await self.cluster.control(op, space)
        else:
            await asyncio.to_thread(self.runtime.control, container_name(self.id, space), op)

    def pause(self) -> None:
        self._require("running")
        assert self.engine is not None
        self.engine.pause()
        self._set("paused")

    def resume(self) -> None:
        self._require("paused")
        assert self.engine is not None
        self.engine.resume()
        self._set("running")

    def stop(self, why: str = "stopped by the user") -> None:
        if self.state == "starting":  # bring-up stops at its next step and tears down
            self._stop_request = why
        elif self.engine is not None and self.state in ("running", "paused"):
            self._set("stopping", why)
            self.engine.request_stop(why)

    def _check_stop(self) -> None:
        """Called between the steps of bring-up (from its thread too): a stop ends it there."""
        if self._stop_request is not None:
            raise _StopRequested(self._stop_request)

    @property
    def over(self) -> bool:
        return self.state in ("stopped", "failed")

    def _teardown_sync(self) -> None:
        """Containers (or services) and networks (the shaper and the logs are done before)."""
        t0 = time.monotonic()
        self.leftovers += self._bringup.undo(self._progress)
        if self.cluster is None and not self.leftovers and not self.runtime.in_use():
            # the last run out puts back the host settings the shaper raised (as rune down)
            for path, value in neighbours.restore().items():
                self.log.publish({"event": "sysctl_restored", "path": path, "value": value})
        self.teardown_s = round(time.monotonic() - t0, 3)
        if self.leftovers:
            self.log.publish({"event": "teardown_incomplete",
                              "left": [x.as_json() for x in self.leftovers]})

    # -- helpers ----------------------------------------------------------------------------
    async def _shape_step(self, matrix: DeltaQMatrix) -> int:
        """One step's ΔQ into the shaper (here, or every node's); robots that failed are
        detached first."""
        if self.cluster is not None:
            return await self.cluster.shape(matrix, set(self.barrier.live))
        if self.node_work is None:
            return 0
        # netlink sends block: keep them off the loop that serves the barrier
        return await asyncio.to_thread(self.node_work.shape, matrix, set(self.barrier.live))

    def _prepare_namespaces(self, master_ip: str) -> None:
        """CONDUIT rules in every space's namespace, then the shaper on every robot's."""
        from channel.shaper import choose_backend

        self.shaper_backend = choose_backend(self.settings.shaper_backend)
        self.shaper = self.shaper_factory(self.shaper_backend)
        self.log.publish({"event": "shaper", "backend": self.shaper_backend})
        self.node_work = NodeWork(self.shaper, master_ip)
        netns = {s: self.runtime.netns(container_name(self.id, s)) for s in self.directory}
        self.usage = SpacesUsage({s: pid for s, ns in netns.items()
                                  if (pid := getattr(ns, "pid", None))})
        self.node_work.prepare([self._on_node(s, netns[s]) for s in self.directory],
                               self._progress)

    def _observe(self, k: int, *step: Any) -> None:
        """Every step, once recorded: the live view; at the release of barrier 0, the spaces'
        counters (every space has started, so start-up is not counted)."""
        if k == 0 and self.usage is not None:
            self.usage.start()
        self.view.observe(k, *step)

    def _on_node(self, space: str, netns) -> SpaceOnNode:
        address = self.directory[space]
        robots = set(self.robots)
        peers = self.experiment.definition.peers(space)
        return SpaceOnNode(
            name=space, netns=netns,
            management_ip=address.management_ip, experiment_ip=address.experiment_ip,
            may_send_to=tuple(self.directory[p].management_ip for p in peers),
            peers={p: self.directory[p].experiment_ip for p in self.deltaq.peers.get(space, ())
                   if p in robots and self.directory[p].experiment_ip})

    def _write_compose(self, doc: dict, file: str = "docker-compose.yml") -> Path:
        from rune_master.site.bringup import write_compose

        return write_compose(doc, self.settings.compose_dir, self.id, file)

    def _progress(self, what: str, done: int, total: int) -> None:
        self.log.publish({"event": "progress", "what": what, "done": done, "total": total})

    def _set(self, state: str, why: str | None = None) -> None:
        self.state, self.why = state, why
        self.log.publish({"event": "state", "state": state, "why": why})

    def _require(self, state: str) -> None:
        if self.state != state:
            raise InvalidState(f"experiment {self.id} is {self.state}, not {state}")

    # -- results ----------------------------------------------------------------------------
    @property
    def folder(self) -> Path:
        return self.settings.results_dir

    @property
    def logs_path(self) -> Path:
        return self.folder / "logs" / self.id

    def metadata(self) -> dict:
        """``run.json``: what ran, how it ended, and what teardown left."""
        scenario = self.experiment.scenario
        state, why = self._outcome or (self.state, self.why)
        meta = {
            "experiment": self.id, "scenario": scenario.name, "scenario_file": scenario.file,
            "definition_file": self.experiment.definition.file, "mode": self.settings.mode,
            "algorithm": scenario.planner.algorithm,
            "planner_setting": scenario.planner.setting, "seed": scenario.seed,
            "shaper_backend": self.shaper_backend, "state": state, "why": why,
            "versions": {"rune-testbed": self.settings.image_tag,
                         "python": platform.python_version(), "kernel": platform.release()},
            "started": _iso(self.started), "ended": _iso(self.ended),
            "robots": len(self.robots), "spaces": len(self.experiment.definition.spaces),
            "map_manager": self.experiment.map_manager.name,
            "teardown_s": self.teardown_s,
            "placement": (None if self.placement is None else
                          {n: self.placement.spaces_on(n) for n in self.placement.nodes}),
            "nodes_lost": dict(self.cluster.lost) if self.cluster is not None else {},
            "agents": self.cluster.report() if self.cluster is not None else None,
            "leftovers": [x.as_json() for x in self.leftovers],
        }
        if self._memory is not None and self.ended is not None:
            meta["memory"] = self._memory.stop()
        if self.usage is not None and self.usage.result is not None:
            meta["usage"] = self.usage.result
        if self.results_error:
            meta["results_error"] = self.results_error
        if self.finish_errors:
            meta["finish_errors"] = list(self.finish_errors)
        if self.logs_missing:
            meta["logs_missing"] = self.logs_missing
        return meta

    def _write_run_files(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / "run.json").write_text(json.dumps(self.metadata(), indent=2) + "\n")
        (self.folder / "scenario.json").write_text(
            json.dumps(self.experiment.scenario.to_json(), indent=2) + "\n")
        self.write_master_log()

    def _write_summary(self) -> None:
        from rune_master.results import write_results

        try:
            write_results(self.folder)
        except Exception as e:  # the logs are on disk: `python -m rune_master.results` redoes it
            self.results_error = f"{type(e).__name__}: {e}"
            self.log.publish({"event": "results_failed", "why": self.results_error})
            self._write_run_files()

    def collect_logs(self, archive_of: Callable[[str], bytes | None] | None = None,
                     known: dict[str, str] | None = None) -> Path:
        """Copy every space's /var/log/rune out of its container (``archive_of`` gives a
        space's archive, by default the runtime's; ``known``: why some have none), and write
        the master's log. A space that took part to the end and left no log fails the run:
        its results would be read as a robot that did nothing (LogsMissing)."""
        folder = self.logs_path
        folder.mkdir(parents=True, exist_ok=True)
        names = [n for n in self.experiment.definition.names if n in self._started()]
        # the copy the stop started (one host), or a new one from the nodes' archives
        copy, self._log_copy = self._log_copy, None
        if copy is None:
            copy = LogCopy(folder, archive_of or self._archive, known=known)
        try:
            copy.finish(names, self._progress)
        finally:
            self.logs_missing = dict(sorted(copy.missing.items()))
            if self.logs_missing:
                self.log.publish({"event": "logs_missing", "spaces": self.logs_missing})
            self.write_master_log()
        # a bring-up that failed explains what it left without a log; so does a failed space
        unexplained = [s for s in self.logs_missing if s not in self.barrier.failed] \
            if self.engine is not None else []
        if unexplained:
            shown = ", ".join(f"{s} ({self.logs_missing[s]})" for s in unexplained[:3])
            more = f" and {len(unexplained) - 3} more" if len(unexplained) > 3 else ""
            raise LogsMissing(f"{len(unexplained)} of {len(names)} spaces left no log: "
                              f"{shown}{more}")
        return folder

    def _archive(self, space: str) -> bytes | None:
        return self.runtime.archive(container_name(self.id, space), SPACE_LOG_DIR)

    def _started(self) -> set[str]:
        """Spaces whose container bring-up made (all of them once bring-up is through)."""
        return set(self._bringup.spaces_made)

    def write_master_log(self) -> Path:
        path = self.logs_path / "master.jsonl"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(json.dumps(e) + "\n" for e in self.log.events))
        return path

    def logs_tarball(self) -> bytes:
        """Every space's logs and the master's, as one tar.gz (``GET …/logs``)."""
        self.write_master_log()
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w:gz") as tar:
            tar.add(self.logs_path, arcname=self.id)
        return buf.getvalue()


def _iso(t: float | None) -> str | None:
    return None if t is None else datetime.fromtimestamp(t, UTC).isoformat()


class InvalidState(RuntimeError):
    """A control call that the experiment's current state does not allow."""


class LogsMissing(RuntimeError):
    """Spaces that took part to the end left no log (run.json's ``logs_missing`` says why)."""


class _StopRequested(Exception):
    """A stop asked for while the experiment was still being brought up."""
