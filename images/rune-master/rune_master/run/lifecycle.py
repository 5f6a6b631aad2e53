"""One experiment's life: created → starting → running ⇄ paused → stopping → stopped | failed.

:class:`ExperimentRun` puts the parts in order and owns no idea of its own: the site where its
spaces run (:mod:`rune_master.site`, which it never asks which one it is), the barrier, the ΔQ
table, the faults and the step loop (:mod:`rune_master.step`), and the results
(:mod:`rune_master.results`). Every space authenticates with its own token.

Every run ends the same way, whether it finished, was stopped, or failed anywhere in bring-up or
stepping (:meth:`ExperimentRun.start`): the shaper lets go, the spaces are told to stop, their
logs are collected, everything is torn down, and ``run.json`` (with the reason and what
teardown left) and the summary are written into the run's results folder. A failure is never
swallowed: the state becomes ``failed`` with a one-line reason, the traceback goes to the
master's log, and an ``error`` event is published.
"""

from __future__ import annotations

import asyncio
import platform
import secrets
import time
import traceback
from collections.abc import Awaitable, Callable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from channel.deltaq import DeltaQMatrix
from rune_master.defaults import FAULTS_FILE
from rune_master.definitions import Experiment
from rune_master.results.plans import PLANS_FILE, PlanLog
from rune_master.results.record import logs_tarball, write_master_log, write_run_files
from rune_master.run.capture import RunCapture
from rune_master.run.events import EventLog
from rune_master.run.memory import MemoryWatch
from rune_master.run.settings import RunSettings
from rune_master.site.base import ServeSpaces, Site, SitePlan
from rune_master.site.placement import Placement
from rune_master.site.resources import Leftover
from rune_master.step.barrier import StepBarrier
from rune_master.step.clock import StepClock
from rune_master.step.deltaq import DeltaQTable, wlan_model
from rune_master.step.engine import StepEngine
from rune_master.step.faults import FaultInjector
from rune_master.tokens import matches
from rune_master.view.live import LiveView
from runespace.protocol import SpaceAddress, SpaceConfig

if TYPE_CHECKING:  # the foxglove extra, imported only when a run asks for it
    from rune_master.view.foxglove.live import FoxgloveLive

STATES = ("created", "starting", "running", "paused", "stopping", "stopped", "failed")

__all__ = ["STATES", "EventLog", "ExperimentRun", "InvalidState", "LogsMissing", "RunSettings",
           "ServeSpaces"]


class ExperimentRun:
    def __init__(self, experiment_id: str, experiment: Experiment, site: Site,
                 settings: RunSettings, placement: Placement | None = None) -> None:
        self.id = experiment_id
        self.experiment = experiment
        self.site = site
        self.settings = settings
        self.placement = placement  # each space's node (all the master's unless a swarm's)
        self.state = "created"
        self.why: str | None = None
        self.log = EventLog()
        self.tokens = {s.name: secrets.token_urlsafe(24) for s in experiment.definition.spaces}
        self.directory: dict[str, SpaceAddress] = {}
        self.ready = asyncio.Event()
        self.leftovers: list[Leftover] = []  # what teardown could not remove
        self.barrier = StepBarrier(experiment.definition.in_barrier)
        scenario = experiment.scenario
        self.robots = [s.name for s in experiment.definition.robots]
        conduits = {r: experiment.definition.peers(r) for r in self.robots}
        self.deltaq = DeltaQTable(wlan_model(scenario, self.robots), self.robots, conduits,
                                  np.random.default_rng(scenario.seed))
        self.clock = StepClock(scenario.step_ms / 1000.0, settings.mode)
        self.faults = FaultInjector(
            experiment.faults, self.barrier, self.deltaq, self.site.control,
            self.clock.step_s, spaces=experiment.definition.names, robots=self.robots,
            map_manager=experiment.map_manager.name, journal=settings.results_dir / FAULTS_FILE,
            publish=self.log.publish)
        self.view = LiveView(scenario)  # what the pages at …/view draw, step by step
        self.plans = PlanLog(settings.results_dir / PLANS_FILE)  # the plans, as they change
        self.foxglove: FoxgloveLive | None = None  # settings.foxglove_port's live server
        self.capture: RunCapture | None = None  # settings.capture's, from bring-up on
        self.mcap_error: str | None = None
        self.engine: StepEngine | None = None
        self.started: float | None = None
        self.ended: float | None = None
        self.teardown_s: float | None = None
        self.results_error: str | None = None
        self.logs_missing: dict[str, str] = {}  # space → why its log could not be had
        #: free-running spaces whose program exited during the run: its status, and when
        self.free_exits: dict[str, dict[str, object]] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self.finish_errors: list[str] = []  # what went wrong while finishing (logs, teardown)
        self._memory: MemoryWatch | None = None
        self._stop_request: str | None = None  # a stop asked for during bring-up
        self._outcome: tuple[str, str] | None = None  # how it ended, once it has

    # -- what a space asks ------------------------------------------------------------------
    def space_of_token(self, token: str) -> str | None:
        for name, t in self.tokens.items():
            if matches(token, t):
                return name
        return None

    def config_for(self, space: str) -> SpaceConfig:
        return self._config(space, self.directory)

    def _config(self, space: str, directory: Mapping[str, SpaceAddress]) -> SpaceConfig:
        kind = self.experiment.definition.space(space).kind
        timeouts = self.settings.timeouts
        return SpaceConfig(experiment=self.id, space=space, kind=kind,
                           step_s=self.clock.step_s, barrier_s=timeouts.barrier_s,
                           first_barrier_s=timeouts.first_barrier(
                               len(self.experiment.definition.spaces)),
                           directory=list(directory.values()),
                           scenario=self.experiment.scenario.to_json())

    @property
    def shaper_backend(self) -> str | None:
        return self.site.backend

    @property
    def compose_file(self) -> Path | None:
        return self.site.compose_file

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
            self._start_foxglove()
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

    def plan(self, serve_spaces: ServeSpaces) -> SitePlan:
        """What the site needs of this run to bring its spaces up."""
        s = self.settings
        return SitePlan(
            experiment_id=self.id, experiment=self.experiment, image_tag=s.image_tag,
            tokens=self.tokens, barrier=self.barrier, peers=self.deltaq.peers,
            config=self._config, serve_spaces=serve_spaces, logs=self.logs_path,
            shaper_backend=s.shaper_backend, profile=s.profile,
            bringup_concurrency=s.bringup_concurrency, compose_dir=s.compose_dir,
            node_socket=s.node_socket, space_port=s.space_port, timeouts=s.timeouts,
            progress=self._progress, publish=self.log.publish, check_stop=self._check_stop,
            capture=self.capture.sink if self.capture is not None else None,
            capture_spec=s.capture, free_exited=self._free_exited)

    def _free_exited(self, space: str, code: int, at: str) -> None:
        """A free-running space's program exited before the run's end (from the site's watch,
        on its thread): recorded, and out of the run from the next step."""
        why = f"its program exited with status {code}"
        self.free_exits[space] = {"exit_code": code, "finished_at": at}
        assert self._loop is not None
        self._loop.call_soon_threadsafe(self._free_out, space, why, code)

    def _free_out(self, space: str, why: str, code: int) -> None:
        step = self.engine.status.step if self.engine is not None else -1
        self.log.publish({"event": "space_exited", "space": space, "exit_code": code,
                          "why": why, "step": step})
        if self.engine is not None:
            self.engine.free_exited(space, why)

    async def _bring_up(self, serve_spaces: ServeSpaces) -> None:
        self._loop = asyncio.get_running_loop()  # the site's watch reports on its thread
        if self.settings.capture is not None and self.settings.capture.spaces:
            self.capture = RunCapture(self.settings.capture, self.settings.results_dir)
        self.directory = await self.site.bring_up(self.plan(serve_spaces))
        self.log.publish({"event": "shaper", "backend": self.site.backend})
        self._check_stop()
        self.ready.set()
        timeouts = self.settings.timeouts
        self.engine = StepEngine(
            barrier=self.barrier, clock=self.clock, deltaq=self.deltaq,
            shape=self._shape_step,
            map_manager=self.experiment.map_manager.name, robots=self.robots,
            barrier_timeout_s=timeouts.barrier_s,
            first_barrier_timeout_s=timeouts.first_barrier(len(self.experiment.definition.spaces)),
            time_limit_s=self.experiment.scenario.time_limit_s, publish=self.log.publish,
            stop_spaces_at_end=False, hook=self.faults, observe=self._observe,
            free=[s.name for s in self.experiment.definition.free_running],
            free_until_s={r.id: r.free.trajectory[-1][0] for r in self.experiment.scenario.robots
                          if r.free is not None and not r.free.steered})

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
        steps = self.engine.status.step + 1 if self.engine is not None else 0
        await self._attempt("usage", lambda: self.site.end(steps))  # before any space stops
        # what a fault froze is thawed first: a frozen space could not take its Stop
        await self._attempt("faults", lambda: self.faults.close(why))
        # the taps go before the shaper and the namespaces they read (capture.json with them)
        await self._attempt("capture", self._close_capture)
        # The shaper lets go of its side (sockets, the scheduler) while the spaces still wait;
        # what it made inside their namespaces goes with the containers. Then the spaces go,
        # one at a time.
        await self._attempt("shaper", self._close_shaping)
        await self._attempt("stop", lambda: self.site.stop_spaces(why))
        self.barrier.stop(why)
        await self._attempt("logs", self._collect_logs)
        lost = next((e for e in self.finish_errors if e.startswith("logs: ")), None)
        if lost is not None and outcome == "stopped":  # results without logs are no results
            outcome, why = "failed", f"{lost} (the run: {why})"
        await self._attempt("teardown", self._teardown)
        self.ended = time.time()
        self._outcome = (outcome, why)  # what run.json records; the state follows once written
        self.plans.close()
        await asyncio.to_thread(self._write_run_files)
        if self.settings.write_summary:
            await asyncio.to_thread(self._write_summary)
        if self.settings.mcap:
            await asyncio.to_thread(self._write_mcap)
        self._set(outcome, why)  # "stopped" or "failed": torn down, and everything on disk
        self._stop_foxglove()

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

    async def _close_capture(self) -> None:
        capture, self.capture = self.capture, None
        if capture is not None:
            await self.site.close_capture()  # a swarm's nodes send their last packets in
            addresses = {name: a.experiment_ip for name, a in self.directory.items()
                         if a.experiment_ip}
            stats = await asyncio.to_thread(capture.close, addresses)
            self.log.publish({"event": "capture", "packets": stats["packets"],
                              "bytes": stats["bytes"], "cpu_s": stats["cpu_s"]})

    async def _close_shaping(self) -> None:
        self.leftovers += await self.site.close_shaping()

    async def _collect_logs(self) -> None:
        """Every space's logs (and the master's); a space that took part to the end and left
        no log fails the run: its results would be read as a robot that did nothing."""
        self.logs_path.mkdir(parents=True, exist_ok=True)
        try:
            missing = await self.site.collect_logs()
        finally:
            await asyncio.to_thread(self.write_master_log)
        self.logs_missing = dict(sorted(missing.items()))
        if not self.logs_missing:
            return
        self.log.publish({"event": "logs_missing", "spaces": self.logs_missing})
        # a bring-up that failed explains what it left without a log; so does a failed space
        unexplained = [s for s in self.logs_missing if s not in self.barrier.failed] \
            if self.engine is not None else []
        if unexplained:
            shown = ", ".join(f"{s} ({self.logs_missing[s]})" for s in unexplained[:3])
            more = f" and {len(unexplained) - 3} more" if len(unexplained) > 3 else ""
            raise LogsMissing(f"{len(unexplained)} of {len(self.site.started())} spaces left "
                              f"no log: {shown}{more}")

    async def _teardown(self) -> None:
        t0 = time.monotonic()
        self.leftovers += await self.site.teardown()
        self.teardown_s = round(time.monotonic() - t0, 3)
        if self.leftovers:
            self.log.publish({"event": "teardown_incomplete",
                              "left": [x.as_json() for x in self.leftovers]})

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

    # -- helpers ----------------------------------------------------------------------------
    async def _shape_step(self, matrix: DeltaQMatrix) -> int:
        """One step's ΔQ into the site's shaper(s); robots that failed are detached first."""
        running = {s.name for s in self.experiment.definition.free_running
                   if s.name not in self.free_exits}  # in no barrier: live while they run
        return await self.site.shape(matrix, set(self.barrier.live) | running)

    def _observe(self, k: int, *step: Any) -> None:
        """Every step, once recorded: the live view; at the release of barrier 0, the site
        (every space has started, so start-up is not counted in what the spaces used)."""
        if k == 0:
            self.site.begin()
        if self.capture is not None:  # the packets from now on carry step k
            self.capture.step(k, step[0], step[2])
            self.site.stamp(k, step[0])  # and those a swarm's nodes take
        self.view.observe(k, *step)
        world = step[1]
        if world is not None:
            self.plans.write(k, step[0], world.plans)
        if self.foxglove is not None:
            self.foxglove.step(self.view.current, world)

    # -- Foxglove (docs/foxglove.md) -----------------------------------------------------------
    def _start_foxglove(self) -> None:
        """The live server, if asked for: a port it cannot have fails the run here, before
        anything is brought up; a failure later stops the server, never the run."""
        if self.settings.foxglove_port is None:
            return
        from rune_master.view.foxglove.live import FoxgloveLive  # the foxglove extra

        def failed(why: str) -> None:
            self.log.publish({"event": "error", "why": f"foxglove: {why} (the live server is "
                              "stopped; the run goes on)"})

        self.foxglove = FoxgloveLive(self.view.scene, self.settings.foxglove_port,
                                     name=f"rune {self.id}", on_failure=failed)
        self.log.listeners.append(self.foxglove.event)
        self.log.publish({"event": "foxglove", "host": "127.0.0.1", "port": self.foxglove.port})

    @property
    def foxglove_port(self) -> int | None:
        """The live Foxglove server's port on 127.0.0.1, while it serves."""
        live = self.foxglove
        return live.port if live is not None and not live.closed else None

    def _stop_foxglove(self) -> None:
        live, self.foxglove = self.foxglove, None
        if live is not None:
            live.close()
            self.log.listeners.remove(live.event)

    def _write_mcap(self) -> None:
        """``run.mcap`` in the results folder; a failure is recorded in run.json, as the
        summary's is."""
        from rune_master.view.foxglove.export import ExportError, export_mcap

        try:
            done = export_mcap(self.folder)
            self.log.publish({"event": "mcap", "path": str(done.path), "bytes": done.bytes,
                              "steps": done.steps, "warnings": done.warnings})
        except (ExportError, OSError) as e:
            self.mcap_error = f"{type(e).__name__}: {e}"
            self.log.publish({"event": "mcap_failed", "why": self.mcap_error})
            self._write_run_files()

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
            "nodes_lost": {}, "agents": None,
            **self.site.report(),
            "leftovers": [x.as_json() for x in self.leftovers],
        }
        if self._memory is not None and self.ended is not None:
            meta["memory"] = self._memory.stop()
        if self.results_error:
            meta["results_error"] = self.results_error
        if self.mcap_error:
            meta["mcap_error"] = self.mcap_error
        if self.plans.error:
            meta["plans_error"] = self.plans.error
        if self.finish_errors:
            meta["finish_errors"] = list(self.finish_errors)
        if self.logs_missing:
            meta["logs_missing"] = self.logs_missing
        if self.free_exits:
            meta["spaces_exited"] = dict(sorted(self.free_exits.items()))
        if self.barrier.failed:  # out of the run, and why (missed a barrier, another protocol)
            meta["spaces_failed"] = dict(self.barrier.failed)
        return meta

    def _write_run_files(self) -> None:
        write_run_files(self.folder, self.metadata(), self.experiment.scenario.to_json(),
                        self.logs_path, self.log.events)

    def _write_summary(self) -> None:
        from rune_master.results import write_results

        try:
            write_results(self.folder)
        except Exception as e:  # the logs are on disk: `python -m rune_master.results` redoes it
            self.results_error = f"{type(e).__name__}: {e}"
            self.log.publish({"event": "results_failed", "why": self.results_error})
            self._write_run_files()

    def write_master_log(self) -> Path:
        return write_master_log(self.logs_path, self.log.events)

    def logs_tarball(self) -> bytes:
        """Every space's logs and the master's, as one tar.gz (``GET …/logs``)."""
        self.write_master_log()
        return logs_tarball(self.logs_path, self.id)


def _iso(t: float | None) -> str | None:
    return None if t is None else datetime.fromtimestamp(t, UTC).isoformat()


class InvalidState(RuntimeError):
    """A control call that the experiment's current state does not allow."""


class LogsMissing(RuntimeError):
    """Spaces that took part to the end left no log (run.json's ``logs_missing`` says why)."""


class _StopRequested(Exception):
    """A stop asked for while the experiment was still being brought up."""
