"""``rune run SCENARIO``: one experiment from the command line, start to teardown.

It runs the master in this process (the same :class:`Testbed` the REST API drives, and the
control API on localhost too, so ``rune status`` works from another terminal), shows progress
while containers come up and while steps run, collects every space's logs into
``results/<scenario>-<timestamp>/``, tears everything down, writes ``summary.json`` and the
plots (:mod:`rune_master.results`, from the folder's files alone), and says where they are.
Ctrl-C stops the run cleanly: logs are kept and teardown still happens.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import platform
import signal
import time
from datetime import UTC, datetime
from pathlib import Path

import docker
import uvicorn
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from rune_master.api import control_app
from rune_master.api_models import ExperimentCreate
from rune_master.cleanup import leftover_text
from rune_master.memory import MemoryWatch
from rune_master.results import write_results
from rune_master.run import ExperimentRun, scenario_json
from rune_master.runtime import DockerRuntime
from rune_master.server import DEFAULT_PORT, control_token, image_tag
from rune_master.testbed import Testbed

console = Console(stderr=True)


def results_folder(root: Path, scenario: str) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    folder = root / f"{scenario}-{stamp}"
    folder.mkdir(parents=True, exist_ok=False)
    return folder


def run_metadata(run: ExperimentRun, body: ExperimentCreate, started: float,
                 ended: float) -> dict:
    scenario = run.experiment.scenario
    return {
        "experiment": run.id, "scenario": scenario.name, "scenario_file": body.scenario,
        "definition_file": body.definition, "mode": run.settings.mode,
        "algorithm": scenario.planner.algorithm, "seed": scenario.seed,
        "shaper_backend": run.shaper_backend, "state": run.state, "why": run.why,
        "versions": {"rune-testbed": image_tag(), "python": platform.python_version(),
                     "kernel": platform.release()},
        "started": datetime.fromtimestamp(started, UTC).isoformat(),
        "ended": datetime.fromtimestamp(ended, UTC).isoformat(),
        "robots": len(run.robots), "spaces": len(run.experiment.definition.spaces),
        "map_manager": run.experiment.map_manager.name,
    }


async def _watch(run: ExperimentRun, total_steps: int) -> None:
    """Progress bars from the run's own events: containers, shaper, steps, logs."""
    queue: asyncio.Queue = asyncio.Queue()
    run.log.subscribers.add(queue)
    bars: dict[str, int] = {}
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[info]}"), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=False) as progress:
        while True:
            event = await queue.get()
            kind = event["event"]
            if kind == "progress":
                what = event["what"]
                if what not in bars:
                    bars[what] = progress.add_task(what, total=event["total"], info="")
                progress.update(bars[what], completed=event["done"])
            elif kind == "step":
                if "steps" not in bars:
                    bars["steps"] = progress.add_task("steps", total=total_steps, info="")
                info = (f"t={event['t']:.2f}s arrived={event['arrived']}/{len(run.robots)} "
                        f"overruns={run.clock.overruns}")
                progress.update(bars["steps"], completed=event["step"] + 1, info=info)
            elif kind == "space_failed":
                progress.console.print(f"[yellow]space {event['space']} failed: {event['why']}")
            elif kind == "state" and event["state"] in ("stopped", "failed"):
                return


async def run_scenario(folder: Path, mode: str | None, algorithm: int | None, results: Path,
                       port: int = DEFAULT_PORT) -> int:
    body = ExperimentCreate(scenario=str(folder / "scenario.yaml"),
                            definition=str(folder / "experiment.rune"), mode=mode,
                            algorithm=algorithm)
    out = results_folder(results, folder.name)
    testbed = Testbed(DockerRuntime(docker.from_env()), image_tag(), Path("compose/generated"),
                      out / "logs")
    run = testbed.create(body)
    server = _control_server(testbed, port)
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGINT, run.stop, "interrupted (Ctrl-C)")
    loop.add_signal_handler(signal.SIGTERM, run.stop, "terminated")
    started = time.time()
    total = int(run.experiment.scenario.time_limit_s / run.clock.step_s) + 1
    console.print(f"experiment {run.id}: {len(run.robots)} robots, mode {run.settings.mode}; "
                  f"control API on http://127.0.0.1:{port}/docs")
    watcher = asyncio.create_task(_watch(run, total))
    memory = MemoryWatch()
    memory.start()
    testbed.start(run.id)
    with contextlib.suppress(Exception):  # a failed run's reason is in its state and log
        await testbed.tasks[run.id]
    await asyncio.wait_for(watcher, 10) if not watcher.done() else None
    ended = time.time()
    meta = run_metadata(run, body, started, ended)
    meta["memory"] = memory.stop()
    (out / "run.json").write_text(json.dumps(meta, indent=2))
    (out / "scenario.json").write_text(json.dumps(scenario_json(run.experiment), indent=2))
    run.write_master_log()
    console.print("tearing down …")
    t0 = time.monotonic()
    await testbed.delete(run.id)
    meta["teardown_s"] = round(time.monotonic() - t0, 3)
    if run.leftovers:
        meta["leftovers"] = run.leftovers
    (out / "run.json").write_text(json.dumps(meta, indent=2))
    console.print(f"teardown took {meta['teardown_s']:.1f} s")
    for why in run.leftovers:
        console.print(f"[yellow]{leftover_text(why)}[/]")
    if server is not None:
        server.should_exit = True
    _results(out)
    console.print(f"[bold]{run.state}[/]: {run.why}\nresults in {out}")
    return 0 if run.state == "stopped" else 1


def _results(out: Path) -> None:
    """summary.json and the plots; a failure here is reported, the run's outcome stands."""
    try:
        s = write_results(out)
    except Exception as e:  # the logs are safe on disk: `python -m rune_master.results` redoes it
        console.print(f"[yellow]results not written: {e}")
        return
    console.print(f"{s['arrived']}/{s['robot_count']} robots arrived, {s['collisions']} "
                  f"collisions, {s['steps']} steps, realtime factor {s['realtime_factor']}")


def _control_server(testbed: Testbed, port: int) -> uvicorn.Server | None:
    """The control API on localhost while the run lasts (skipped if the port is taken)."""
    config = uvicorn.Config(control_app(testbed, control_token()), host="127.0.0.1", port=port,
                            log_level="error", lifespan="off")
    server = uvicorn.Server(config)
    task = asyncio.get_running_loop().create_task(server.serve())
    task.add_done_callback(lambda t: t.exception() if not t.cancelled() else None)
    return server
