"""Command line of the channel package: ``python -m channel qomet SCENARIO.xml [--compat MODE]``.

Reads a QOMET XML scenario and prints QOMET's ``.out`` text (``%`` comments, then one row per
connection and step) to stdout, so outputs can be diffed against a real QOMET run.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np

from channel.radio import Compat
from channel.scenario import ScenarioError, load_scenario, simulate


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m channel", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    qomet = commands.add_parser("qomet", help="run a QOMET XML scenario, print the .out text")
    qomet.add_argument("scenario", help="QOMET scenario XML file")
    qomet.add_argument("--compat", choices=[m.value for m in Compat], default=Compat.DEFAULT.value,
                       help="imitate a QOMET release's quirks (default: the intended model)")
    qomet.add_argument("--seed", type=int, default=0, help="seed of the shadowing generator")
    qomet.add_argument("--no-interference", action="store_true",
                       help="ignore other stations (QOMET considers them by default)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
        lines = simulate(scenario, Compat.parse(args.compat), not args.no_interference,
                         np.random.default_rng(args.seed))
        out = sys.stdout
        for line in lines:
            out.write(line + "\n")
    except (ScenarioError, OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
