"""Scenario 5 on one engine and across a local three-node swarm, in real time: ``make
bench-multihost``.

Both runs are the user's own command (``rune run``), on the same machine, one after the other:
first on the host's engine, then with ``DOCKER_HOST`` at the swarm's manager and the same
scenario's 100 robots placed ``any`` (the Map Manager on the manager's node), the swarm made by
``tests/multihost/cluster.sh``. On one machine the CPU is the same, so what the second run adds
is the overhead of the swarm and its agents. One line per run, then the last line:

    multihost: nodes=3 robots=100 realtime_factor=… overrun_steps=… agent_apply_p95_ms=…
               master_cpu_ms_per_step=… bringup_s=… single_overrun_steps=…
               single_master_cpu_ms_per_step=…

Targets: overrun steps no more than the single-engine run's + 1 % of the steps; agent apply p95
≤ 20 ms; the master's CPU per step with three nodes no higher than with one.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "support"))
from clusterctl import MANAGER, NODE_SOCKET, cluster  # noqa: E402
from rune_text import rune_definition  # noqa: E402

RUNE = ROOT / ".venv" / "bin" / "rune"
SCENARIO = ROOT / "scenarios" / "scenario5"
# Scenario 5 over the swarm: the Map Manager on the master's node, robots anywhere.
SPREAD = rune_definition({"rb[001-100]": "any"})


def run(folder: Path, results: Path, env: dict[str, str], what: str) -> dict:
    before = set(results.glob("scenario5-*"))
    cmd = [str(RUNE), "run", str(folder), "--mode", "realtime", "--results", str(results)]
    print(f"# {what}: {' '.join(cmd)}", flush=True)
    status = subprocess.run(cmd, cwd=ROOT, env=env).returncode
    (folder_made,) = sorted(set(results.glob("scenario5-*")) - before)
    s = json.loads((folder_made / "summary.json").read_text())
    s["exit"], s["results"] = status, str(folder_made)
    p = s["profile"]
    print(f"run: {what} arrived={s['arrived']}/{s['robot_count']} collisions={s['collisions']} "
          f"steps={s['steps']} realtime_factor={s['realtime_factor']} "
          f"overrun_steps={s['overrun_steps']} "
          f"master_cpu_ms_per_step={s['master_cpu_ms_per_step']} "
          f"agent_apply_ms={p.get('agent_apply_ms')} spaces_ms={p.get('spaces_ms')} "
          f"bringup_s={s['bringup_s']} results={s['results']}", flush=True)
    return s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=str(ROOT / "results" / "bench-multihost"))
    ap.add_argument("--keep-cluster", action="store_true", help="do not `down` at the end")
    ap.add_argument("--single", metavar="RESULTS_DIR",
                    help="a single-engine scenario 5 run already made on this machine (its "
                         "results folder) instead of running one first")
    args = ap.parse_args()
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    version = subprocess.run([sys.executable, "-c", "import importlib.metadata as m; "
                              "print(m.version('rune-testbed'))"],
                             capture_output=True, text=True, check=True).stdout.strip()
    host_env = {k: v for k, v in os.environ.items() if k != "DOCKER_HOST"}
    if args.single:
        single = json.loads((Path(args.single) / "summary.json").read_text())
        single["exit"] = 0 if single.get("state") == "stopped" else 1
    else:
        single = run(SCENARIO, results, host_env, "one engine")

    up = cluster("up", "3", *(f"{n}:{version}" for n in ("robot", "mapmanager", "rune-master")))
    if up.returncode != 0:
        print(up.stderr, file=sys.stderr)
        return 1
    try:
        spread = results / "scenario5"
        spread.mkdir(exist_ok=True)
        (spread / "scenario.yaml").write_text((SCENARIO / "scenario.yaml").read_text())
        (spread / "experiment.rune").write_text(SPREAD)
        swarm_env = {**host_env, "DOCKER_HOST": MANAGER, "RUNE_NODE_SOCKET": NODE_SOCKET}
        multi = run(spread, results, swarm_env, "three nodes")
    finally:
        if not args.keep_cluster:
            cluster("down")
    apply = (multi["profile"].get("agent_apply_ms") or {}).get("p95")
    print(f"multihost: nodes=3 robots={multi['robot_count']} "
          f"realtime_factor={multi['realtime_factor']} overrun_steps={multi['overrun_steps']} "
          f"agent_apply_p95_ms={apply} master_cpu_ms_per_step={multi['master_cpu_ms_per_step']} "
          f"bringup_s={multi['bringup_s']} single_overrun_steps={single['overrun_steps']} "
          f"single_master_cpu_ms_per_step={single['master_cpu_ms_per_step']}", flush=True)
    ok = (multi["exit"] == 0 and single["exit"] == 0
          and multi["overrun_steps"] <= single["overrun_steps"] + 0.01 * multi["steps"]
          and apply is not None and apply <= 20
          and multi["master_cpu_ms_per_step"] <= single["master_cpu_ms_per_step"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
