"""The testbed: every experiment this master runs, and the one facade the HTTP side calls.

The control API (:mod:`.api`) and the live view's routes (:mod:`.view_routes`) translate HTTP
into calls on :class:`Testbed` and show what it answers (the API's pydantic models, the live
view's model): neither reaches into a run's engine, barrier, clock or faults. The container
engine and the shaper factory are injected so tests can swap them.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import secrets
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from channel.capture.capture import Capture as CaptureSink
from channel.capture.capture import Reader
from channel.shaper import AUTO, BACKENDS, MEDIUM, Shaper
from rune_master.control.api_models import (
    ExperimentCreate,
    ExperimentStatus,
    FaultStatus,
    Link,
    LinkQuality,
    SpaceStatus,
)
from rune_master.control.inputs import NO_INPUTS, InputFolders, InputRefused
from rune_master.defaults import COMPOSE_DIR, RESULTS_DIR, TIMEOUTS, Timeouts
from rune_master.definitions import (
    DefinitionError,
    Experiment,
    FaultModel,
    load_definition,
    load_scenario_file,
    parse_definition,
    read_scenario,
)
from rune_master.definitions.experiment import combine, free_running_problems
from rune_master.definitions.rune import select_spaces
from rune_master.run.events import EventLog
from rune_master.run.lifecycle import ExperimentRun, InvalidState
from rune_master.run.settings import RunSettings
from rune_master.site.choose import site_for
from rune_master.site.containers import Runtime
from rune_master.site.placement import Placement, place
from rune_master.step.space_endpoint import SpaceEndpoint
from rune_master.view.live import LiveView
from runespace.scenario import Capture


class UnknownExperiment(KeyError):
    pass


def read_experiment(body: ExperimentCreate, inputs: InputFolders = NO_INPUTS) -> Experiment:
    """Both files of an experiment, from inline text or paths below ``inputs``' folders;
    DefinitionError on any problem in them, InputRefused for a path outside."""
    scenario_path = inputs.resolve(body.scenario, "scenario") if body.scenario else None
    definition_path = inputs.resolve(body.definition, "definition") if body.definition else None
    experiment = combine(
        lambda: (load_scenario_file(scenario_path) if scenario_path
                 else read_scenario(body.scenario_text or "", "<scenario_text>")),
        lambda: (load_definition(definition_path) if definition_path
                 else parse_definition(body.definition_text or "", "<definition_text>")))
    scenario = experiment.scenario
    planner = dataclasses.replace(
        scenario.planner, algorithm=body.algorithm or scenario.planner.algorithm,
        setting=body.planner_setting or scenario.planner.setting)
    scenario = dataclasses.replace(
        scenario, mode=body.mode or scenario.mode, planner=planner,
        seed=scenario.seed if body.seed is None else body.seed)
    if problems := free_running_problems(scenario, experiment.definition):
        raise DefinitionError(problems)
    unknown = sorted(set(body.profile) - set(experiment.definition.names))
    if unknown:
        raise DefinitionError.at(body.definition or "<definition_text>", 1, 1,
                                 f"profile: no SPACE named {', '.join(unknown)}")
    return dataclasses.replace(experiment, scenario=scenario)


class Testbed:
    __test__ = False  # not a pytest class, despite the name

    def __init__(self, runtime: Runtime, image_tag: str, results_dir: Path = RESULTS_DIR,
                 compose_dir: Path = COMPOSE_DIR,
                 shaper_factory: Callable[[str], Shaper] = BACKENDS.create,
                 write_summary: bool = True, inputs: InputFolders = NO_INPUTS,
                 timeouts: Timeouts = TIMEOUTS) -> None:
        self.runtime = runtime
        self.timeouts = timeouts  # every run's (``rune check-space`` shortens barrier 0's)
        self.inputs = inputs
        self.image_tag = image_tag
        self.results_dir = Path(results_dir)
        self.compose_dir = Path(compose_dir)
        self.shaper_factory = shaper_factory
        self.write_summary = write_summary
        self.runs: dict[str, ExperimentRun] = {}
        self.tasks: dict[str, asyncio.Task] = {}
        self._parsing = asyncio.Semaphore(1)
        self._endpoint = SpaceEndpoint(self.space_of_token)

    def create(self, body: ExperimentCreate) -> ExperimentRun:
        """A new run, nothing started yet; a problem with either file, or a SPACE whose host
        names no usable node, is a DefinitionError naming FILE:LINE:COL; a path outside the
        input folders is InputRefused."""
        return self._add(body, *self.prepare(body))

    async def create_in_thread(self, body: ExperimentCreate) -> ExperimentRun:
        """:meth:`create` with its reading and parsing on a thread (one at a time), so that
        the event loop (the API, the barriers of running experiments) goes on meanwhile; every
        input's size is bounded, so the parse is too (docs/design.md, "Untrusted input")."""
        async with self._parsing:
            prepared = await asyncio.to_thread(self.prepare, body)
        return self._add(body, *prepared)

    def prepare(self, body: ExperimentCreate) -> tuple[Experiment, Placement]:
        """The experiment read and placed on the engine's nodes; touches no run."""
        if body.shaper != AUTO and body.shaper not in BACKENDS.names():
            raise InputRefused("shaper", f"unknown shaper backend {body.shaper!r}; known: "
                                         f"{', '.join(BACKENDS.names())}, or {AUTO!r}")
        experiment = read_experiment(body, self.inputs)
        nodes, local, _ = self.runtime.nodes()
        return experiment, place(experiment.definition, nodes, local)

    def _add(self, body: ExperimentCreate, experiment: Experiment,
             placement: Placement) -> ExperimentRun:
        exp_id = "e" + secrets.token_hex(4)
        shaper = body.shaper
        if experiment.scenario.network.per_receiver:
            if shaper not in (AUTO, MEDIUM):
                raise InputRefused("shaper", f"the scenario asks for the per-receiver medium "
                                             f"(network.medium: per_receiver); the sender-side "
                                             f"backend {shaper!r} cannot give it")
            shaper = MEDIUM
        if experiment.definition.free_running and placement is not None \
                and placement.spans_nodes:
            first = experiment.definition.free_running[0]
            raise InputRefused("definition", f"{first.where or first.name}: free-running "
                               "spaces run on one engine for now (the Map Manager's position "
                               "endpoints and the exit watch are the local engine's); this "
                               "definition places spaces on other nodes")
        capture = experiment.scenario.capture
        if body.capture is not None:  # --capture: these robots, both taps
            robots = [r.name for r in experiment.definition.robots]
            chosen: list[str] = []
            for pattern in body.capture:
                try:
                    chosen += [r for r in select_spaces(pattern, robots) if r not in chosen]
                except ValueError as err:
                    raise InputRefused("capture", f"{pattern!r}: {err}") from err
            capture = Capture(tuple(chosen), snaplen=capture.snaplen if capture else 256)
        settings = RunSettings(image_tag=self.image_tag, mode=experiment.scenario.mode,
                               results_dir=self._folder(experiment.scenario.name, exp_id),
                               shaper_backend=shaper, compose_dir=self.compose_dir,
                               write_summary=self.write_summary,
                               profile=tuple(body.profile), mcap=body.mcap,
                               foxglove_port=body.foxglove_port, timeouts=self.timeouts,
                               capture=capture)
        site = site_for(self.runtime, placement, self.shaper_factory)
        run = ExperimentRun(exp_id, experiment, site, settings,
                            placement)
        self.runs[exp_id] = run
        return run

    def _folder(self, scenario: str, exp_id: str) -> Path:
        """A results folder of its own: ``<scenario>-<UTC time>``, the id added on a clash;
        always directly inside the results folder (the scenario's name is checked to be one
        path component, and this says so again where the folder is made)."""
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        folder = self.results_dir / f"{scenario}-{stamp}"
        taken = folder.exists() or any(r.folder == folder for r in self.runs.values())
        folder = folder.with_name(f"{folder.name}-{exp_id}") if taken else folder
        if folder.parent != self.results_dir or folder.name.startswith("."):
            raise ValueError(f"results folder {folder} is not directly in {self.results_dir}")
        return folder

    def get(self, exp_id: str) -> ExperimentRun:
        try:
            return self.runs[exp_id]
        except KeyError:
            raise UnknownExperiment(exp_id) from None

    def start(self, exp_id: str) -> asyncio.Task:
        run = self.get(exp_id)
        if run.state != "created":
            raise InvalidState(f"experiment {exp_id} is {run.state}; only a created one starts")
        task = self.tasks[exp_id] = asyncio.create_task(run.start(self._serve_spaces),
                                                        name=f"experiment {exp_id}")
        return task

    async def _serve_spaces(self, host: str, port: int) -> asyncio.AbstractServer:
        """The space endpoint, bound to one management network's gateway address only."""
        return await self._endpoint.serve(host, port)

    def space_of_token(self, token: str) -> tuple[ExperimentRun, str] | None:
        for run in self.runs.values():
            space = run.space_of_token(token)
            if space is not None:
                return run, space
        return None

    async def wait(self, exp_id: str) -> ExperimentRun:
        """Until the run is over (stopped or failed, torn down, results written)."""
        task = self.tasks.get(exp_id)
        if task is not None:
            await asyncio.shield(task)
        return self.get(exp_id)

    async def delete(self, exp_id: str) -> None:
        """Stop the run if it runs, wait for its teardown, and forget it."""
        run = self.get(exp_id)
        run.stop("deleted")
        task = self.tasks.pop(exp_id, None)
        if task is not None and not task.done():
            try:
                await asyncio.wait_for(asyncio.shield(task), run.settings.timeouts.delete_s)
            except TimeoutError:  # stuck: cancelling still finishes it (teardown, run.json)
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        del self.runs[exp_id]

    async def close(self) -> None:
        for exp_id in list(self.runs):
            await self.delete(exp_id)

    # -- what the HTTP side shows and asks ---------------------------------------------------
    def status(self, exp_id: str) -> ExperimentStatus:
        """Where one experiment is: state, step, emulated time, each space, the results."""
        run = self.get(exp_id)
        s = run.engine.status if run.engine else None
        spaces = [SpaceStatus(name=sp.name, kind=sp.kind,
                              state="failed" if sp.name in run.barrier.failed else "live",
                              why=run.barrier.failed.get(sp.name))
                  for sp in run.experiment.definition.spaces]
        return ExperimentStatus(
            id=run.id, state=run.state, why=run.why, step=s.step if s else -1,
            emulated_s=s.emulated_s if s else 0.0, mode=run.settings.mode,
            overruns=s.overruns if s else 0, shaper_backend=run.shaper_backend,
            robots_arrived=len(s.arrived) if s else 0, spaces=spaces, results=str(run.folder),
            foxglove_port=run.foxglove_port,
            leftovers=[x.text() for x in run.leftovers], faults_in_force=run.faults.in_force())

    def statuses(self) -> list[ExperimentStatus]:
        return [self.status(exp_id) for exp_id in self.runs]

    def pause(self, exp_id: str) -> None:
        self.get(exp_id).pause()

    def resume(self, exp_id: str) -> None:
        self.get(exp_id).resume()

    def stop(self, exp_id: str) -> None:
        self.get(exp_id).stop()

    def links(self, exp_id: str) -> list[Link]:
        """ΔQ of every ordered robot pair a CONDUIT joins, now, and which are overridden."""
        table = self.get(exp_id).deltaq
        return [Link(src=s, dst=d, quality=LinkQuality.of(table.delta_q(s, d)),
                     overridden=(s, d) in table.overrides)
                for s in table.nodes for d in table.peers[s]]

    def set_link(self, exp_id: str, src: str, dst: str, quality: LinkQuality) -> Link:
        """The user's override of one pair from the next step on; KeyError names an unknown
        robot, ValueError a robot to itself."""
        if src == dst:
            raise ValueError(f"a link from {src!r} to itself")
        self.get(exp_id).deltaq.set_override(src, dst, quality.delta_q())
        return Link(src=src, dst=dst, quality=quality, overridden=True)

    def clear_link(self, exp_id: str, src: str, dst: str) -> bool:
        """The override gone (False: there was none); KeyError names an unknown robot."""
        return self.get(exp_id).deltaq.clear_override(src, dst)

    def faults(self, exp_id: str) -> list[FaultStatus]:
        """The journal: every fault planned, posted, in force or over, with its outcome."""
        return [FaultStatus(**r) for r in self.get(exp_id).faults.journal_json()]

    def post_faults(self, exp_id: str, models: list[FaultModel]) -> list[FaultStatus]:
        """Faults into a running (or paused) experiment; FaultRejected names what is wrong."""
        run = self.get(exp_id)
        if run.state not in ("running", "paused"):
            raise InvalidState(f"experiment {exp_id} is {run.state}; faults go into a running "
                               "one (a scenario's faults: list plans them before)")
        added = run.faults.post(models)
        records = {r["id"]: r for r in run.faults.journal_json()}
        return [FaultStatus(**records[f.id]) for f in added]

    def events(self, exp_id: str) -> EventLog:
        """The experiment's events: those so far, and a subscription to those to come."""
        return self.get(exp_id).log

    def capture_reader(self, exp_id: str, spaces: list[str] | None) -> tuple[CaptureSink, Reader]:
        """A live copy of a running experiment's capture (of ``spaces``, all when None)."""
        run = self.get(exp_id)
        capture = run.capture
        if capture is None:
            raise InvalidState(f"experiment {exp_id} captures nothing now: start it with a "
                               "capture: section or --capture (docs/capture.md)")
        if spaces is not None:
            unknown = [s for s in spaces if s not in capture.spec.spaces]
            if unknown:
                raise InputRefused("spaces", f"not captured by this run: {unknown[:5]}; it "
                                             f"captures {list(capture.spec.spaces)[:20]}")
        return capture.sink, capture.sink.subscribe(spaces)

    def logs_tarball(self, exp_id: str) -> bytes:
        return self.get(exp_id).logs_tarball()

    def live_view(self, exp_id: str) -> LiveView | None:
        """What the live view draws of a running experiment, step by step (None: a run that
        records none)."""
        return getattr(self.get(exp_id), "view", None)

    def live_info(self, exp_id: str) -> dict:
        """What the page shows beside the world: the run's state and the step engine's health."""
        run = self.get(exp_id)
        status = run.engine.status if run.engine is not None else None
        return {"state": run.state, "paused": run.state == "paused", "why": run.why,
                "overruns": run.clock.overruns, "late": run.clock.late,
                "live": len(run.barrier.live), "arrived": len(status.arrived) if status else 0,
                "collisions": status.collisions if status else 0,
                "faults": run.faults.in_force()}

    def over(self, exp_id: str) -> bool:
        return self.get(exp_id).over
