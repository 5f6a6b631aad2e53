"""``python -m rune_master.results RESULTS_DIR [RESULTS_DIR …] [--compare OUT] [--no-plots]``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from rune_master.results import ResultsError, write_results
from rune_master.results.summary import faults_line


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rune_master.results",
                                     description="(re)write summary.json and the plots of runs")
    parser.add_argument("folders", nargs="+", type=Path, help="results/<scenario>-<timestamp>")
    parser.add_argument("--no-plots", action="store_true", help="only summary.json")
    parser.add_argument("--compare", type=Path, metavar="PNG",
                        help="also draw time to goal of every folder side by side (Figure 7.1)")
    args = parser.parse_args(argv)
    summaries = []
    for folder in args.folders:
        try:
            s = write_results(folder, plots=not args.no_plots)
        except ResultsError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        summaries.append(s)
        print(f"{folder}: {s['arrived']}/{s['robot_count']} arrived, {s['collisions']} "
              f"collisions, {s['steps']} steps, realtime factor {s['realtime_factor']}")
        if line := faults_line(s):
            print(f"{folder}: {line}")
    if args.compare:
        from rune_master.results.plots import time_to_goal

        labels = [f"{s['scenario']} alg {s['algorithm']} ({s['mode']})" for s in summaries]
        time_to_goal(summaries, labels, args.compare)
        print(f"wrote {args.compare}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
