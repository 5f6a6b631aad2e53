"""The ``rune`` command: one entry point for the user, each verb implemented where its idea lives.

Imports are lazy so that ``rune plan`` or ``rune validate`` need neither Docker nor the network.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from rune_master.defaults import COMPOSE_DIR, CONTROL_PORT, RESULTS_DIR, VIEW_PORT


def _down(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from rune_master.ops.cleanup import down

    with Progress(transient=True) as progress:
        bars: dict[str, object] = {}

        def show(what: str, done: int, total: int) -> None:
            if what not in bars:
                bars[what] = progress.add_task(what, total=total)
            progress.update(bars[what], completed=done)

        removed, restored = down(experiment=args.experiment, progress=show)
    print(removed.summary())
    for path, value in restored.items():
        print(f"put back {path} = {value}")
    if not args.verify:
        return 1 if removed.left else 0
    # the engine's own miscount is said apart (above), not counted as ours
    return _verify(args, engines={x.name for x in removed.left if x.engine_miscount})


def _verify(args: argparse.Namespace, engines: set[str] | None = None) -> int:
    import docker

    from rune_master.ops.verify import report, traces
    from rune_master.site.shared_runtime import kept

    client = docker.from_env()
    found = [t for t in traces(client)
             if not (t.kind == "network" and t.name in (engines or set()))]
    print(report(found, kept(client)))
    return 1 if found else 0


def _validate(args: argparse.Namespace) -> int:
    from rune_master.definitions.validate import run_validate

    return run_validate(args.files)


def _plan(args: argparse.Namespace) -> int:
    """Planning is the robot's: its offline planner runs as its own process (``robot.offline``)
    and gets the scenario as a space does, resolved, as JSON."""
    import json
    import subprocess
    from pathlib import Path

    offline = [sys.executable, "-m", "robot.offline"]
    if not (Path(args.problem).is_dir() or args.problem.endswith((".yaml", ".yml"))):
        return subprocess.run([*offline, "--problem", args.problem]).returncode
    from rune_master.definitions import DefinitionError, load_scenario

    target = Path(args.problem)
    try:
        scenario = load_scenario(target / "scenario.yaml" if target.is_dir() else target)
    except DefinitionError as e:
        print(e)
        return 1
    budget = [] if args.expansions is None else ["--expansions", str(args.expansions)]
    budget += ["--time-limit", str(args.time_limit)]
    return subprocess.run([*offline, *budget], input=json.dumps(scenario.to_json()),
                          text=True).returncode


def _run(args: argparse.Namespace) -> int:
    import asyncio
    from pathlib import Path

    from rune_master.definitions.validate import run_validate
    from rune_master.run_command import run_scenario

    folder = Path(args.scenario.rstrip("/"))
    status = run_validate([str(folder)])
    if status != 0:
        return status
    import uvloop

    # uvloop: the master's barrier and endpoint cost about a quarter less per step than on asyncio's
    # own loop (make bench-barrier).
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        return runner.run(run_scenario(folder, args.mode, args.algorithm, Path(args.results),
                                       args.port, planner_setting=args.planner, seed=args.seed,
                                       profile=args.profile, mcap=args.mcap,
                                       foxglove_port=args.foxglove, shaper=args.shaper,
                                       capture=args.capture))


def _check_space(args: argparse.Namespace) -> int:
    from rune_master.check_space import check_space, image_problem

    problem = image_problem(args.image)
    if problem:
        print(f"rune check-space: {problem}", file=sys.stderr)
        return 2
    return check_space(args.image, Path(args.results))


def _export(args: argparse.Namespace) -> int:
    from rune_master.view.foxglove.export import ExportError, default_out, export_mcap

    out = Path(args.mcap) if args.mcap else default_out(Path(args.results))
    try:
        done = export_mcap(Path(args.results), out,
                           warn=lambda text: print(f"rune export: warning: {text}",
                                                   file=sys.stderr))
    except ExportError as e:
        print(f"rune export: {e}", file=sys.stderr)
        return 1
    print(f"wrote {done.path}: {done.steps} steps, {done.robots} robots, {done.messages} "
          f"messages, {done.bytes:,} bytes" + (f" ({len(done.warnings)} warnings)"
                                                if done.warnings else ""))
    return 0


def _results_folder_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", help="a run's results folder (run.json, scenario.json, logs/)")


def _port(text: str) -> int:
    value = int(text)
    if not 1024 <= value <= 65_535:
        raise argparse.ArgumentTypeError(f"{value} is not a port from 1024 to 65535")
    return value


def _reproduce(args: argparse.Namespace) -> int:
    from rune_master.reproduction import analyse_only

    out = Path(args.out)
    try:
        lines = (analyse_only(out, Path(args.runs) if args.runs else None) if args.analyse_only
                 else _reproduce_runs(args, out))
    except FileNotFoundError as e:  # no scenario folder, or no records to analyse
        print(f"rune reproduce: {e}", file=sys.stderr)
        return 2
    if lines is None:
        return 130
    print(f"statistics, table and figures in {out}")
    for line in lines:
        print(line)
    return 0


def _reproduce_runs(args: argparse.Namespace, out: Path) -> list[str] | None:
    """The runs with a progress bar; the ``reproduce:`` lines, or None after Ctrl-C."""
    import time

    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from rune_master.reproduction import reproduce
    from rune_master.reproduction.matrix import RunKey

    seeds = range(args.first_seed, args.first_seed + args.seeds)
    total = len(args.scenarios) * len(args.settings) * len(args.algorithms) * len(seeds)
    console = Console()
    started = time.monotonic()
    ran: list[float] = []
    with Progress(TextColumn("{task.description}"), BarColumn(),
                  TextColumn("{task.completed}/{task.total} runs {task.fields[eta]}"),
                  TimeElapsedColumn(), console=console) as progress:
        bar = progress.add_task("reproduce", total=total, eta="")

        def on_run(key: RunKey, record: dict, reused: bool) -> None:
            if not reused:
                ran.append(record.get("wall_s") or 0.0)
            done = progress.tasks[bar].completed + 1
            left = total - done
            eta = (f"about {left * sum(ran) / len(ran) / 60:.0f} min left"
                   if ran and left else "")
            progress.update(bar, advance=1, eta=eta)
            arrived = f"{record.get('arrived')}/{record.get('robot_count')} arrived, " \
                f"{record.get('collisions')} collisions" if record.get("robots") else ""
            how = "kept" if reused else f"{record.get('wall_s', 0):.0f} s"
            progress.console.print(f"{key.name}: {record.get('state')} {arrived} ({how})"
                                   + ("" if record.get("state") == "stopped"
                                      else f" — {record.get('why')}"))

        try:
            lines = reproduce(out, Path(args.scenarios_dir), args.scenarios, args.settings,
                              seeds, args.algorithms, on_run=on_run)
        except KeyboardInterrupt:
            progress.stop()
            console.print(f"interrupted: {len(ran)} runs recorded in {out}/runs.jsonl this "
                          "time; the same command resumes from there")
            return None
    console.print(f"{len(ran)} runs in {(time.monotonic() - started) / 60:.1f} min "
                  f"({total - len(ran)} kept from {out}/runs.jsonl)")
    return lines


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} is below 0")
    return value


def _api(args: argparse.Namespace, method: str, path: str):
    import httpx

    from rune_master.control.server import control_token

    url = f"http://127.0.0.1:{args.port}{path}"
    headers = {"Authorization": f"Bearer {control_token(create=False)}"}
    try:
        response = httpx.request(method, url, headers=headers, timeout=30)
    except httpx.HTTPError as e:
        raise SystemExit(f"rune: no master at {url} ({e}); start one with `rune serve`") from None
    if response.status_code >= 400:
        raise SystemExit(f"rune: {method} {path}: {response.status_code} {response.text}")
    return response


def _agent(args: argparse.Namespace) -> int:
    from rune_master.site.swarm.agent import main

    return main()


def _status(args: argparse.Namespace) -> int:
    import json

    path = f"/v1/experiments/{args.id}" if args.id else "/v1/experiments"
    print(json.dumps(_api(args, "GET", path).json(), indent=2))
    return 0


def _logs(args: argparse.Namespace) -> int:
    data = _api(args, "GET", f"/v1/experiments/{args.id}/logs").content
    out = args.output or f"{args.id}-logs.tar.gz"
    with open(out, "wb") as f:
        f.write(data)
    print(f"wrote {out} ({len(data)} bytes)")
    return 0


def _serve(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rune_master.control.server import serve

    serve(args.host, args.port, Path(args.compose_dir), Path(args.results),
          [Path(f) for f in args.inputs] if args.inputs else None)
    return 0


def _view(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rune_master.control.server import serve_view

    serve_view(Path(args.results), args.host, args.port)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rune", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("serve", help="serve the REST control API (localhost, token required)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=CONTROL_PORT)
    p.add_argument("--compose-dir", default=str(COMPOSE_DIR),
                   help="where the compose file of each experiment is written")
    p.add_argument("--results", default=str(RESULTS_DIR),
                   help="each experiment's results folder goes in here")
    p.add_argument("--inputs", action="append", metavar="DIR",
                   help="a folder whose files a request may name by path (repeatable; "
                   "default: ./scenarios if it exists; anything else is sent inline)")
    p.set_defaults(func=_serve)

    p = sub.add_parser("view", help="replay a finished run in the browser: the live view's page "
                                    "over its results folder, with a time slider")
    _results_folder_argument(p)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=VIEW_PORT)
    p.set_defaults(func=_view)

    p = sub.add_parser("down", help="remove every container, network and volume the testbed made")
    p.add_argument("--experiment", help="only this experiment id (default: all of them)")
    p.add_argument("--verify", action="store_true",
                   help="then list what the testbed left on this machine; exit 1 if anything is (a "
                        "network the engine miscounts is named above, not counted)")
    p.set_defaults(func=_down)

    p = sub.add_parser("verify", help="list what the testbed left on this machine: labelled "
                                      "resources, scheduler processes, nft tables in live "
                                      "namespaces, raised sysctls (exit 1 if any)")
    p.set_defaults(func=_verify)

    p = sub.add_parser("validate", help="check RUNE definition and scenario files")
    p.add_argument("files", nargs="+",
                   help="RUNE files (.rune), scenario files (.yaml) or scenario directories")
    p.set_defaults(func=_validate)

    p = sub.add_parser("run", help="run one scenario folder end to end")
    p.add_argument("scenario", help="a folder holding scenario.yaml and experiment.rune")
    p.add_argument("--algorithm", type=int, choices=(1, 2), help="default: the scenario's")
    p.add_argument("--mode", choices=("realtime", "fast"), help="default: the scenario's")
    p.add_argument("--planner", choices=("project", "thesis"),
                   help="planner setting (thesis: section 3.2 as written); default: the scenario's")
    p.add_argument("--seed", type=_non_negative, help="the run's root seed (shadowing, planner); "
                   "default: the scenario's")
    p.add_argument("--profile", nargs="+", default=[], metavar="SPACE",
                   help="run these spaces' step loops under cProfile: <space>.prof in the "
                   "run's logs (python -m pstats)")
    p.add_argument("--results", default=str(RESULTS_DIR),
                   help="results go to RESULTS/<scenario>-<t>/")
    p.add_argument("--port", type=int, default=CONTROL_PORT,
                   help="control API port while it runs")
    p.add_argument("--mcap", action="store_true",
                   help="write the run as MCAP (run.mcap) into its results folder at the end")
    p.add_argument("--shaper", default="auto", metavar="BACKEND",
                   help="where and how the experiment network is shaped (default auto: the "
                   "sender-side backend this kernel has, netem or nfqueue; medium: per "
                   "receiver and per hop, on the bridge, broadcast and multicast too; one "
                   "engine only)")
    p.add_argument("--foxglove", nargs="?", type=_port, const=8765, metavar="PORT",
                   help="serve the run live over Foxglove's WebSocket protocol on "
                   "127.0.0.1:PORT (default 8765; no token: localhost and read-only)")
    p.add_argument("--capture", action="append", metavar="PATTERN",
                   help="capture these robots (an id, a [lo-hi] range or a glob, as in "
                   "CONDUITs; may be repeated) on both taps into the results' capture.pcapng "
                   "(docs/capture.md)")
    p.set_defaults(func=_run)

    p = sub.add_parser("check-space", help="run a robot image in a small real experiment "
                       "beside the Map Manager and a reference robot, and report step by step "
                       "what it did wrong against the space protocol (docs/spaces.md); exit 1 "
                       "if anything")
    p.add_argument("image", help="the robot's image (without a tag: the master's version)")
    p.add_argument("--results", default=str(RESULTS_DIR),
                   help="the check's run goes to RESULTS/check-space-<t>/")
    p.set_defaults(func=_check_space)

    p = sub.add_parser("export", help="a results folder as a file Foxglove and Lichtblick open "
                                      "(docs/foxglove.md)")
    _results_folder_argument(p)
    p.add_argument("--mcap", nargs="?", const="", required=True, metavar="OUT",
                   help="write MCAP (Foxglove's JSON schemas), to OUT (default: "
                   "RESULTS/run.mcap)")
    p.set_defaults(func=_export)

    p = sub.add_parser("reproduce", help="chapter 7 over many seeds: scenarios x planner "
                       "settings x algorithms 1, 2 x seeds in fast mode, then statistics and "
                       "figures (resumes from OUT/runs.jsonl)")
    p.add_argument("--scenarios", nargs="+", default=["scenario3", "scenario4"])
    p.add_argument("--settings", nargs="+", choices=("thesis", "project"),
                   default=["thesis", "project"])
    p.add_argument("--algorithms", nargs="+", type=int, choices=(1, 2), default=[1, 2],
                   help="run only these algorithms' cells (the records of the others are "
                   "kept and paired with them)")
    p.add_argument("--seeds", type=_non_negative, default=20, help="how many (default 20)")
    p.add_argument("--first-seed", type=_non_negative, default=1)
    p.add_argument("--scenarios-dir", default="scenarios")
    p.add_argument("--out", default=str(RESULTS_DIR / "reproduce"),
                   help="runs, runs.jsonl, statistics.json, table.md and the figures")
    p.add_argument("--analyse-only", action="store_true",
                   help="run nothing: statistics and figures of the runs recorded already")
    p.add_argument("--runs", help="with --analyse-only: a runs.jsonl elsewhere "
                   "(e.g. docs/reproduction/runs.jsonl)")
    p.set_defaults(func=_reproduce)

    p = sub.add_parser("agent", help="one node's agent of an experiment across a swarm (the "
                                     "master deploys it; configured by its environment)")
    p.set_defaults(func=_agent)

    p = sub.add_parser("status", help="state of the experiments of a running master")
    p.add_argument("id", nargs="?", help="one experiment (default: all)")
    p.add_argument("--port", type=int, default=CONTROL_PORT)
    p.set_defaults(func=_status)

    p = sub.add_parser("logs", help="fetch an experiment's logs as a tar.gz")
    p.add_argument("id")
    p.add_argument("-o", "--output", help="file to write (default: ID-logs.tar.gz)")
    p.add_argument("--port", type=int, default=CONTROL_PORT)
    p.set_defaults(func=_logs)

    p = sub.add_parser("plan", help="solve one planning problem (JSON), or plan every robot of "
                                    "a scenario offline (FOLDER or .yaml), and print the result")
    p.add_argument("problem", help="a problem JSON file, - for standard input, or a scenario "
                                   "folder or file")
    p.add_argument("--expansions", type=int, default=None,
                   help="scenario: budget each plan in expansions, not CPU time (repeatable)")
    p.add_argument("--time-limit", type=float, default=120.0, metavar="S",
                   help="scenario: plan for at most S seconds of wall time (default 120)")
    p.set_defaults(func=_plan)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except BrokenPipeError:  # `rune validate … | head`: the reader has all it wants
        # Python flushes stdout again at exit; point it at /dev/null so that is quiet too
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
