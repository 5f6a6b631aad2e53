"""Every thesis scenario with both algorithms, one ``rune run`` after another: ``make scenarios``.

Each run is the user's own command (``rune run scenarios/<name> --algorithm A --mode M``, real
containers, real shaping); this script only chooses the runs and reads their ``summary.json``.
One line per run:

    scenario: name=<s> algorithm=<a> mode=<m> arrived=<n>/<N> collisions=<c> steps=<k>
              realtime_factor=<f> overrun_steps=<o> late_steps=<l> bringup_s=<b> teardown_s=<t>
              testbed_peak_mb=<p> results=<folder>

and a last line ``scenarios: runs=<n> all_arrived=<bool> collisions=<total>``. Exit status 1 if a
run failed, a robot did not arrive, or anything collided.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RUNE = ROOT / ".venv" / "bin" / "rune"
SCENARIOS = ("scenario1", "scenario2", "scenario3", "scenario4", "scenario5")


def newest(results: Path, name: str, before: set[Path]) -> Path | None:
    found = sorted(set(results.glob(f"{name}-*")) - before)
    return found[-1] if found else None


def run_one(name: str, algorithm: int, mode: str, results: Path) -> dict | None:
    before = set(results.glob(f"{name}-*"))
    cmd = [str(RUNE), "run", f"scenarios/{name}", "--algorithm", str(algorithm), "--mode", mode,
           "--results", str(results)]
    print(f"# {' '.join(cmd)}", flush=True)
    status = subprocess.run(cmd, cwd=ROOT).returncode
    folder = newest(results, name, before)
    if folder is None or not (folder / "summary.json").exists():
        print(f"scenario: name={name} algorithm={algorithm} mode={mode} failed "
              f"(exit {status}, no summary)", flush=True)
        return None
    s = json.loads((folder / "summary.json").read_text())
    s["results"] = str(folder.relative_to(ROOT) if folder.is_relative_to(ROOT) else folder)
    s["exit"] = status
    memory = s.get("memory") or {}
    print(f"scenario: name={name} algorithm={algorithm} mode={mode} "
          f"arrived={s['arrived']}/{s['robot_count']} collisions={s['collisions']} "
          f"steps={s['steps']} realtime_factor={s['realtime_factor']} "
          f"overrun_steps={s['overrun_steps']} late_steps={s.get('late_steps')} "
          f"bringup_s={s.get('bringup_s')} teardown_s={s.get('teardown_s')} "
          f"testbed_peak_mb={memory.get('testbed_peak_mb')} results={s['results']}", flush=True)
    return s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="*", default=list(SCENARIOS))
    ap.add_argument("--algorithms", nargs="*", type=int, default=[1, 2])
    ap.add_argument("--mode", default="fast", choices=("fast", "realtime"))
    ap.add_argument("--realtime", nargs="*", default=["scenario5"],
                    help="scenarios also run in real time with algorithm 2 (default scenario5)")
    ap.add_argument("--results", default=str(ROOT / "results"))
    args = ap.parse_args()
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    runs = [(n, a, args.mode) for n in args.scenarios for a in args.algorithms]
    runs += [(n, 2, "realtime") for n in args.realtime if (n, 2, "realtime") not in runs]
    summaries = [run_one(n, a, m, results) for n, a, m in runs]
    ok = [s for s in summaries if s is not None]
    all_arrived = len(ok) == len(runs) and all(s["arrived"] == s["robot_count"] for s in ok)
    collisions = sum(s["collisions"] for s in ok)
    print(f"scenarios: runs={len(runs)} all_arrived={all_arrived} collisions={collisions}")
    return 0 if all_arrived and collisions == 0 and all(s["exit"] == 0 for s in ok) else 1


if __name__ == "__main__":
    sys.exit(main())
