"""Scenario 5's results as MCAP: ``make bench-export``.

Exports a results folder of scenario 5 (given with ``--results``, or made first by running
scenario 5 in fast mode, about a few minutes) with ``rune export --mcap``'s own function, and
checks the bar of issue 36: the export takes less than a tenth of the run's emulated time. Last
line:

    export: robots=100 steps=… mcap_bytes=… export_s=…
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

from rune_master.view.foxglove.export import export_mcap  # noqa: E402


def _run_scenario5(results: Path) -> Path:
    from rune_master.run_command import run_scenario

    os.chdir(ROOT)  # the scenario and compose paths are repo-relative
    code = asyncio.run(run_scenario(Path("scenarios/scenario5"), "fast", None, results, port=0))
    if code != 0:
        sys.exit(f"bench-export: scenario 5 did not finish (exit {code}); see {results}")
    (folder,) = results.glob("scenario5-*")
    return folder


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, help="a results folder of scenario 5 (default: "
                    "run scenario 5 in fast mode first)")
    ap.add_argument("--out", type=Path, help="the MCAP file (default: a temporary one)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="rune-bench-export-") as tmp:
        folder = args.results or _run_scenario5(Path(tmp) / "results")
        out = args.out or Path(tmp) / "scenario5.mcap"
        started = time.perf_counter()
        done = export_mcap(folder, out, warn=lambda w: print(f"warning: {w}", file=sys.stderr))
        took = time.perf_counter() - started
        bar = done.emulated_s / 10
        print(f"{done.steps} steps ({done.emulated_s:.1f} s emulated), {done.messages} "
              f"messages; bar: under {bar:.1f} s ({'met' if took < bar else 'MISSED'})")
        print(f"export: robots={done.robots} steps={done.steps} mcap_bytes={done.bytes} "
              f"export_s={took:.2f}")
        return 0 if took < bar else 1


if __name__ == "__main__":
    sys.exit(main())
