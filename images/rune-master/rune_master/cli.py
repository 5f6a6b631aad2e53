"""The ``rune`` command: one entry point for the user, each verb implemented where its idea lives.

Imports are lazy so that ``rune plan`` or ``rune validate`` need neither Docker nor the network.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence


def _down(args: argparse.Namespace) -> int:
    from rune_master.cleanup import down

    removed = down(experiment=args.experiment)
    print(removed.summary())
    return 0


def _validate(args: argparse.Namespace) -> int:
    from rune_master.definitions.validate import run_validate

    return run_validate(args.files)


def _plan(args: argparse.Namespace) -> int:
    from robot.planner.problem import run_plan_command

    return run_plan_command(args.problem)


def _run(args: argparse.Namespace) -> int:
    from rune_master.definitions.validate import run_validate

    # Until the step engine lands (issues 6 and 9), `rune run` checks the experiment and says so.
    folder = args.scenario.rstrip("/")
    status = run_validate([f"{folder}/scenario.yaml", f"{folder}/experiment.rune"])
    if status == 0:
        print(f"rune run: {folder} is valid; running experiments is not implemented yet "
              "(see README, 'What does not work yet')", file=sys.stderr)
        return 2
    return status


def _serve(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rune_master.server import serve

    serve(args.host, args.port, Path(args.compose_dir), Path(args.logs_dir))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rune", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("serve", help="serve the REST control API (localhost, token required)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8470)
    p.add_argument("--compose-dir", default="compose/generated",
                   help="where the compose file of each experiment is written")
    p.add_argument("--logs-dir", default="results/runs",
                   help="where each experiment's logs are collected")
    p.set_defaults(func=_serve)

    p = sub.add_parser("down", help="remove every container, network and volume the testbed made")
    p.add_argument("--experiment", help="only this experiment id (default: all of them)")
    p.set_defaults(func=_down)

    p = sub.add_parser("validate", help="check RUNE definition and scenario files")
    p.add_argument("files", nargs="+")
    p.set_defaults(func=_validate)

    p = sub.add_parser("run", help="run one scenario folder end to end")
    p.add_argument("scenario", help="a folder holding scenario.yaml and experiment.rune")
    p.add_argument("--algorithm", type=int, choices=(1, 2), default=2)
    p.add_argument("--mode", choices=("realtime", "fast"), default="realtime")
    p.set_defaults(func=_run)

    p = sub.add_parser("plan", help="solve one planning problem (JSON) and print the result")
    p.add_argument("problem", help="path to a problem JSON file, or - for standard input")
    p.set_defaults(func=_plan)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    return func(args)


if __name__ == "__main__":
    sys.exit(main())
