"""What a capture costs: ``make bench-capture``.

Scenario 5 (100 robots) in real time with ten robots captured on both taps, the user's own
``rune run scenarios/scenario5 --mode realtime --capture "rb[001-010]"`` (real containers, real
shaping, real taps); this script only reads its ``summary.json``. The last line:

    capture: robots=100 captured=10 overrun_pct=<%> capture_cpu_ms_per_step=<ms> bytes=<b>
             packets=<p> arrived=<a>/<n> collisions=<c> results=<folder>

``capture_cpu_ms_per_step`` is the capture thread's own CPU time (``thread_time``: reading the
taps and writing the file) over the run's steps; ``bytes`` and ``packets`` are what the taps
took (original lengths). The bar: at most 1 % of steps overrun, as without a capture.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RUNE = ROOT / ".venv" / "bin" / "rune"
CAPTURED = "rb[001-010]"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=str(ROOT / "results" / "bench-capture"))
    ap.add_argument("--scenario", default="scenario5")
    args = ap.parse_args()
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    before = set(results.glob(f"{args.scenario}-*"))
    cmd = [str(RUNE), "run", f"scenarios/{args.scenario}", "--mode", "realtime",
           "--capture", CAPTURED, "--results", str(results)]
    print(f"# {' '.join(cmd)}", flush=True)
    started = time.monotonic()
    status = subprocess.run(cmd, cwd=ROOT).returncode
    found = sorted(set(results.glob(f"{args.scenario}-*")) - before)
    if not found or not (found[-1] / "summary.json").exists():
        print(f"capture: failed (exit {status}, no summary after "
              f"{time.monotonic() - started:.0f} s)")
        return 1
    s = json.loads((found[-1] / "summary.json").read_text())
    capture = s.get("capture") or {}
    steps = s.get("steps") or 0
    overrun = round(100.0 * s["overrun_steps"] / steps, 2) if steps else None
    cpu = round(capture["cpu_s"] * 1e3 / steps, 3) if steps and capture else None
    pairs = capture.get("pairs", [])
    worst = max(pairs, key=lambda p: abs((p.get("loss") or 0) - p["model"]["loss"]),
                default=None) if pairs else None
    if worst is not None:
        print(f"# {len(pairs)} captured pairs exchanged packets; the furthest from its model: "
              f"{worst['sender']}→{worst['receiver']} loss {worst['loss']} against "
              f"{worst['model']['loss']} (99 % {worst['model']['loss_99']}), "
              f"{worst['sent']} packets")
    print(f"capture: robots={s['robot_count']} captured={len(capture.get('spaces', []))} "
          f"overrun_pct={overrun} capture_cpu_ms_per_step={cpu} "
          f"bytes={capture.get('bytes')} packets={capture.get('packets')} "
          f"arrived={s['arrived']}/{s['robot_count']} collisions={s['collisions']} "
          f"results={found[-1]}")
    return 0 if status == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
