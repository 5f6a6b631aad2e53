"""How many robots one host keeps in real time: ``make bench-scale``.

Scenario 5 (100 robots) and its larger copies at the same density, scenario6-150 and
scenario6-200, each once in real time with Algorithm 2, one after another; each run is the
user's own ``rune run scenarios/<name> --mode realtime --algorithm 2`` (real containers, real
shaping), and this script only reads its ``summary.json``. One line per run:

    scale: robots=<n> overrun_pct=<%> robot_cpu_ms_per_step=<ms> spaces_p95_ms=<ms>
           bringup_s=<s> teardown_s=<s> mem_mib_per_robot=<MiB> arrived=<a>/<n> collisions=<c>
           results=<folder>

``bringup_s`` is the start to every container running with its namespaces prepared;
``teardown_s`` the stop to the run's end (the spaces told to stop one at a time, each one's
logs copied out and its container removed as the next stops, then the networks and volumes:
summary ``finish_s``).
``robot_cpu_ms_per_step`` and ``mem_mib_per_robot`` are the robot containers' own cgroup
counters over the stepping (summary ``usage``), so the interpreter's wake-ups and the kernel's
work for them count too. Then ``scale: largest_realtime=<n>``: the most robots that ran with at
most 1 % of steps overrun, every robot arrived and nothing collided (0 if none did). A figure,
``scale.png``, sets the per-robot CPU and the step's spaces time against the number of robots.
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
SCENARIOS = {100: "scenario5", 150: "scenario6-150", 200: "scenario6-200"}
#: A run keeps real time if at most this share of its steps overran.
REALTIME_OVERRUN_PCT = 1.0


def run_one(robots: int, name: str, results: Path) -> dict:
    """One real-time run; its line's fields (``failed`` set when it left no summary)."""
    before = set(results.glob(f"{name}-*"))
    cmd = [str(RUNE), "run", f"scenarios/{name}", "--mode", "realtime", "--algorithm", "2",
           "--results", str(results)]
    print(f"# {' '.join(cmd)}", flush=True)
    started = time.monotonic()
    status = subprocess.run(cmd, cwd=ROOT).returncode
    found = sorted(set(results.glob(f"{name}-*")) - before)
    if not found or not (found[-1] / "summary.json").exists():
        return {"robots": robots, "failed": f"exit {status}, no summary",
                "wall_s": round(time.monotonic() - started, 1)}
    s = json.loads((found[-1] / "summary.json").read_text())
    usage = s.get("usage") or {}
    steps = s.get("steps") or 0
    return {
        "robots": robots,
        "overrun_pct": round(100.0 * s["overrun_steps"] / steps, 2) if steps else None,
        "robot_cpu_ms_per_step": usage.get("robot_cpu_ms_per_step"),
        "spaces_p95_ms": ((s.get("profile") or {}).get("spaces_ms") or {}).get("p95"),
        "bringup_s": s.get("bringup_s"), "teardown_s": s.get("finish_s"),
        "removal_s": s.get("teardown_s"), "init_s": s.get("init_s"),
        "mem_mib_per_robot": usage.get("mem_mib_per_robot"),
        "arrived": s["arrived"], "robot_count": s["robot_count"], "collisions": s["collisions"],
        "exit": status, "results": str(found[-1].relative_to(ROOT)
                                       if found[-1].is_relative_to(ROOT) else found[-1]),
        "parts": ((s.get("profile") or {}).get("robot_cpu_parts") or {}).get("mean_ms"),
    }


def line(r: dict) -> str:
    if "failed" in r:
        return f"scale: robots={r['robots']} failed ({r['failed']})"
    return (f"scale: robots={r['robots']} overrun_pct={r['overrun_pct']} "
            f"robot_cpu_ms_per_step={r['robot_cpu_ms_per_step']} "
            f"spaces_p95_ms={r['spaces_p95_ms']} bringup_s={r['bringup_s']} "
            f"teardown_s={r['teardown_s']} mem_mib_per_robot={r['mem_mib_per_robot']} "
            f"arrived={r['arrived']}/{r['robot_count']} collisions={r['collisions']} "
            f"results={r['results']}")


def keeps_real_time(r: dict) -> bool:
    return ("failed" not in r and r["exit"] == 0 and r["overrun_pct"] is not None
            and r["overrun_pct"] <= REALTIME_OVERRUN_PCT
            and r["arrived"] == r["robot_count"] and r["collisions"] == 0)


def figure(runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in runs if "failed" not in r]
    if not ok:
        return
    fig, (cpu, spaces) = plt.subplots(1, 2, figsize=(10, 4))
    n = [r["robots"] for r in ok]
    cpu.plot(n, [r["robot_cpu_ms_per_step"] for r in ok], "o-")
    cpu.set(xlabel="robots", ylabel="CPU per robot per step (ms, cgroup)",
            title="a robot's cost")
    spaces.plot(n, [r["spaces_p95_ms"] for r in ok], "o-", label="spaces p95")
    spaces.axhline(250, color="grey", ls="--", label="step (250 ms)")
    spaces.set(xlabel="robots", ylabel="ms", title="release → last arrival")
    spaces.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="*", type=int, default=sorted(SCENARIOS),
                    choices=sorted(SCENARIOS))
    ap.add_argument("--results", default=str(ROOT / "results" / "bench-scale"))
    args = ap.parse_args()
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    runs = []
    for n in args.robots:
        runs.append(run_one(n, SCENARIOS[n], results))
        print(line(runs[-1]), flush=True)
    (results / "scale.jsonl").write_text("".join(json.dumps(r) + "\n" for r in runs))
    figure(runs, results / "scale.png")
    largest = max((r["robots"] for r in runs if keeps_real_time(r)), default=0)
    print(f"scale: largest_realtime={largest}")
    return 0 if all("failed" not in r for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
