"""The testbed: every experiment this master runs, and the one place the API calls into.

The routers in :mod:`.api` translate HTTP into calls on :class:`Testbed` (STYLE item 10: a thin
API layer); the Docker runtime and the shaper factory are injected so tests can swap them.
"""

from __future__ import annotations

import asyncio
import dataclasses
import secrets
from collections.abc import Callable
from pathlib import Path

from channel.shaper import BACKENDS, Shaper
from rune_master.api_models import ExperimentCreate
from rune_master.definitions import (
    Experiment,
    load_definition,
    load_scenario,
    parse_definition,
    parse_scenario,
)
from rune_master.definitions.experiment import combine
from rune_master.run import ExperimentRun, RunSettings
from rune_master.runtime import Runtime
from rune_master.space_endpoint import serve_spaces_task


class UnknownExperiment(KeyError):
    pass


def read_experiment(body: ExperimentCreate) -> Experiment:
    """Both files of an experiment, from paths or inline text; DefinitionError on any problem."""
    experiment = combine(
        lambda: (load_scenario(body.scenario) if body.scenario
                 else parse_scenario(body.scenario_text or "", "<scenario_text>")),
        lambda: (load_definition(body.definition) if body.definition
                 else parse_definition(body.definition_text or "", "<definition_text>")))
    scenario = experiment.scenario
    if body.mode or body.algorithm:
        planner = dataclasses.replace(scenario.planner,
                                      algorithm=body.algorithm or scenario.planner.algorithm)
        scenario = dataclasses.replace(scenario, mode=body.mode or scenario.mode, planner=planner)
    return Experiment(scenario, experiment.definition)


class Testbed:
    __test__ = False  # not a pytest class, despite the name

    def __init__(self, runtime: Runtime, image_tag: str, compose_dir: Path, logs_dir: Path,
                 shaper_factory: Callable[[str], Shaper] = BACKENDS.create) -> None:
        self.runtime = runtime
        self.image_tag = image_tag
        self.compose_dir = compose_dir
        self.logs_dir = logs_dir
        self.shaper_factory = shaper_factory
        self.runs: dict[str, ExperimentRun] = {}
        self.tasks: dict[str, asyncio.Task] = {}

    def create(self, body: ExperimentCreate) -> ExperimentRun:
        experiment = read_experiment(body)
        exp_id = "e" + secrets.token_hex(4)
        settings = RunSettings(image_tag=self.image_tag, mode=experiment.scenario.mode,
                               shaper_backend=body.shaper, compose_dir=self.compose_dir,
                               logs_dir=self.logs_dir)
        run = ExperimentRun(exp_id, experiment, self.runtime, self.shaper_factory, settings)
        self.runs[exp_id] = run
        return run

    def get(self, exp_id: str) -> ExperimentRun:
        try:
            return self.runs[exp_id]
        except KeyError:
            raise UnknownExperiment(exp_id) from None

    def start(self, exp_id: str) -> None:
        run = self.get(exp_id)
        if run.state != "created":
            from rune_master.run import InvalidState

            raise InvalidState(f"experiment {exp_id} is {run.state}; only a created one starts")
        self.tasks[exp_id] = asyncio.create_task(run.start(self._serve_spaces))

    def _serve_spaces(self, host: str, port: int) -> asyncio.Task:
        """The space endpoint, bound to one management network's gateway address only."""
        return serve_spaces_task(self.space_of_token, host, port)

    def space_of_token(self, token: str) -> tuple[ExperimentRun, str] | None:
        for run in self.runs.values():
            space = run.space_of_token(token)
            if space is not None:
                return run, space
        return None

    async def delete(self, exp_id: str) -> None:
        run = self.get(exp_id)
        run.stop("deleted")
        task = self.tasks.pop(exp_id, None)
        if task is not None:
            try:
                await asyncio.wait_for(task, 30)
            except Exception:  # the run's own failure is already in its log
                task.cancel()
        await run.teardown()
        del self.runs[exp_id]

    async def close(self) -> None:
        for exp_id in list(self.runs):
            await self.delete(exp_id)
