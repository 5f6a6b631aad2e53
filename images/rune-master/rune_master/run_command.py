"""``rune run SCENARIO``: one experiment from the command line, start to teardown.

It runs the master in this process (the same :class:`Testbed` the REST API drives, and the
control API on localhost too, so ``rune status`` works from another terminal) and shows progress
while containers come up, while steps run, while logs are collected and while it tears down. The
run itself collects the logs into ``results/<scenario>-<timestamp>/``, tears everything down and
writes ``run.json``, ``summary.json`` and the plots (:mod:`rune_master.results`, from the folder's
files alone), whether it finished or failed; this command says how it ended, in one line, and
exits 1 unless it finished. Ctrl-C stops the run cleanly: logs are kept and teardown still
happens.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import socket
from pathlib import Path

import docker
import uvicorn
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from rune_master.control.api import control_app
from rune_master.control.api_models import ExperimentCreate
from rune_master.control.inputs import InputFolders, InputRefused
from rune_master.control.server import bind_control_port, control_token, image_tag, token_source
from rune_master.control.testbed import Testbed
from rune_master.defaults import CONTROL_PORT
from rune_master.definitions import DefinitionError
from rune_master.results.summary import faults_line
from rune_master.run.lifecycle import ExperimentRun
from rune_master.site.containers import DockerRuntime

console = Console(stderr=True)


async def _watch(run: ExperimentRun, total_steps: int) -> None:
    """Progress bars from the run's own events: containers, shaper, steps, logs, teardown."""
    queue: asyncio.Queue = asyncio.Queue()
    run.log.subscribers.add(queue)
    bars: dict[str, int] = {}
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[info]}"), TimeElapsedColumn())
    try:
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
                    progress.console.print(f"[yellow]space {event['space']} failed: "
                                           f"{event['why']}")
                elif kind == "error":
                    progress.console.print(f"[red]error: {event['why']}")
                elif kind == "state" and event["state"] in ("stopped", "failed"):
                    return
    finally:
        run.log.subscribers.discard(queue)


async def run_scenario(folder: Path, mode: str | None, algorithm: int | None, results: Path,
                       port: int = CONTROL_PORT, testbed: Testbed | None = None,
                       planner_setting: str | None = None, seed: int | None = None,
                       profile: list[str] | None = None, mcap: bool = False,
                       foxglove_port: int | None = None, shaper: str = "auto",
                       capture: list[str] | None = None) -> int:
    """Run one scenario folder to its end; 0 when it finished, 1 when it failed."""
    body = ExperimentCreate(scenario=str(folder / "scenario.yaml"),
                            definition=str(folder / "experiment.rune"), mode=mode,
                            algorithm=algorithm, planner_setting=planner_setting, seed=seed,
                            profile=profile or [], mcap=mcap, foxglove_port=foxglove_port,
                            shaper=shaper, capture=capture)
    listening = bind_control_port(port)  # before anything starts: a taken port fails at once
    port = listening.getsockname()[1]
    # the files of the folder the user named, and no others (the control API is up meanwhile)
    testbed = testbed or Testbed(DockerRuntime(docker.from_env()), image_tag(), results,
                                 inputs=InputFolders.of([folder]))
    try:
        run = testbed.create(body)
    except (DefinitionError, InputRefused) as e:  # e.g. a SPACE on a node that is not there
        listening.close()
        console.print(str(e))
        return 1
    server = _control_server(testbed, listening)
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGINT, run.stop, "interrupted (Ctrl-C)")
    loop.add_signal_handler(signal.SIGTERM, run.stop, "terminated")
    total = int(run.experiment.scenario.time_limit_s / run.clock.step_s) + 1
    console.print(f"experiment {run.id}: {len(run.robots)} robots, mode {run.settings.mode}; "
                  f"control API on http://127.0.0.1:{port}/docs; live view on "
                  f"http://127.0.0.1:{port}/v1/experiments/{run.id}/view (sign in with the "
                  f"token in {token_source()})")
    if foxglove_port is not None:
        console.print(f"Foxglove: open ws://127.0.0.1:{foxglove_port} in Foxglove or Lichtblick "
                      "(no token: localhost and read-only)")
    watcher = asyncio.create_task(_watch(run, total))
    try:
        testbed.start(run.id)
        await testbed.wait(run.id)
    finally:
        loop.remove_signal_handler(signal.SIGINT)
        loop.remove_signal_handler(signal.SIGTERM)
        server.should_exit = True
        watcher.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await watcher
    report(run)
    return 0 if run.state == "stopped" else 1


def report(run: ExperimentRun) -> None:
    """How the run ended, in a few lines: its outcome first, on one line."""
    summary = run.folder / "summary.json"
    if summary.exists():
        s = json.loads(summary.read_text())
        if s["arrived"] is None:
            console.print(f"[red]arrivals and collisions unknown: the Map Manager's log is "
                          f"missing; {s['steps']} steps")
        else:
            free = sum(bool(r.get("free")) for r in s["robots"])  # they have no goal
            also = f" (and {free} free-running)" if free else ""
            console.print(f"{s['arrived']}/{s['robot_count'] - free} robots arrived{also}, "
                          f"{s['collisions']} collisions, {s['steps']} steps, realtime factor "
                          f"{s['realtime_factor']}")
        if exited := s.get("spaces_exited"):
            console.print("[yellow]exited early: " + "; ".join(
                f"{k} (status {v['exit_code']})" for k, v in exited.items()))
        for space, v in ((s.get("programs") or {}).get("iperf3") or {}).items():
            console.print(f"iperf3 server {space}: {v['seconds']} s reported, "
                          f"{v['received_bytes'] / 1e6:.1f} MB received (iperf3.png)")
        if sent := (s.get("programs") or {}).get("delivery"):
            console.print(f"state to {sent['base']}: " + ", ".join(
                f"{k} {v['delivered']}/{v['sent']}" for k, v in sent["publishers"].items())
                + " delivered (delivery.png)")
        if missing := s.get("logs_missing"):
            console.print(f"[red]no log of {len(missing)} spaces: "
                          + "; ".join(f"{k}: {v}" for k, v in list(missing.items())[:5]))
        if line := faults_line(s):
            console.print(line)
    elif run.results_error:
        console.print(f"[yellow]summary not written: {run.results_error}")
    if run.teardown_s is not None:
        console.print(f"teardown took {run.teardown_s:.1f} s")
    for left in run.leftovers:
        console.print(f"[yellow]{left.text()}[/]")
    colour = "bold" if run.state == "stopped" else "bold red"
    console.print(f"[{colour}]{run.state}[/]: {run.why}\nresults in {run.folder}")


def _control_server(testbed: Testbed, sock: socket.socket) -> uvicorn.Server:
    """The control API on localhost while the run lasts, on the socket already bound."""
    config = uvicorn.Config(control_app(testbed, control_token()), log_level="error",
                            lifespan="off")
    server = uvicorn.Server(config)
    asyncio.get_running_loop().create_task(server.serve(sockets=[sock]))
    return server
