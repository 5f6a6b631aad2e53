"""``rune view`` of a long run: start-up and a window's cost at a million steps.

Writes a synthetic results folder (``view_support.write_long_run``: scenario 2's pair driving
to and fro, about 640 bytes of logs a step) unless ``--folder`` has one already, then measures
in this process: the replay's start-up (wall and CPU time, traced peak memory), and the windows
of frames at the run's end, middle and start (wall and CPU time, traced peak). CPU time is the
figure to compare on a shared machine. Last line:

    replay: steps=… logs_mb=… start_s=… start_cpu_s=… start_peak_mb=… window=… window_ms_max=…
            window_cpu_ms_max=… window_peak_mb_max=… rss_mb=…
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "support"))
from view_support import write_long_run  # noqa: E402

from rune_master.view.replay import Replay  # noqa: E402


def measure(folder: Path) -> dict[str, float]:
    """Timed first, then again under tracemalloc (which slows Python several times over)."""
    wall, cpu = time.perf_counter(), time.process_time()
    replay = Replay(folder)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    ends = (replay.windows - 1, replay.windows // 2, 0)
    times = []
    for w in ends:
        w_wall, w_cpu = time.perf_counter(), time.process_time()
        size = len(replay.window_json(w))
        times.append((time.perf_counter() - w_wall, time.process_time() - w_cpu))
        print(f"window {w}: {times[-1][0] * 1e3:.0f} ms ({times[-1][1] * 1e3:.0f} ms CPU), "
              f"{size:,} bytes")
    tracemalloc.start()
    again = Replay(folder)
    peak = tracemalloc.get_traced_memory()[1]
    peaks = []
    for w in ends:
        tracemalloc.reset_peak()
        again.window_json(w)
        peaks.append(tracemalloc.get_traced_memory()[1])
    tracemalloc.stop()
    return {"steps": replay.steps, "start_s": wall, "start_cpu_s": cpu,
            "start_peak_mb": peak / 1e6, "window": replay.window,
            "window_ms_max": max(t[0] for t in times) * 1e3,
            "window_cpu_ms_max": max(t[1] for t in times) * 1e3,
            "window_peak_mb_max": max(peaks) / 1e6}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--folder", type=Path, help="a long run written before (kept)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        folder = args.folder or Path(tmp) / "run"
        if not (folder / "run.json").exists():
            started = time.perf_counter()
            write_long_run(folder, args.steps)
            print(f"wrote {args.steps:,} steps in {time.perf_counter() - started:.1f} s")
        size = sum(p.stat().st_size for p in folder.rglob("*.jsonl")) / 1e6
        got = measure(folder)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"replay: steps={got['steps']} logs_mb={size:.0f} start_s={got['start_s']:.2f} "
          f"start_cpu_s={got['start_cpu_s']:.2f} start_peak_mb={got['start_peak_mb']:.2f} "
          f"window={got['window']} window_ms_max={got['window_ms_max']:.0f} "
          f"window_cpu_ms_max={got['window_cpu_ms_max']:.0f} "
          f"window_peak_mb_max={got['window_peak_mb_max']:.2f} rss_mb={rss:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
