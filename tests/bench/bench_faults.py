"""A seeded fault campaign: ``make faults`` (scenarios 3 and 4, fast mode, every kind of fault).

For each run the campaign draws a fault list from its seed (a kill, a random kill repeated, a
pause under the barrier timeout, a partition, isolations, link faults on one field, then a pause
of the robot killed, which is skipped), writes it into a copy of the scenario's ``faults:``, and
runs the user's own command (``rune run <folder> --mode fast``), then ``rune verify``. The last
run ends by killing the Map Manager, so the campaign also sees a run fail cleanly and the fault
it never reached skipped. One line per run, then the last line:

    faults: runs=<n> injected=<n> applied=<n> healed=<n> skipped=<n> leaked=<n> lost_logs=<n>
            collisions=<n> failed=<n> seed=<s> journal=<digest>

``leaked``: things ``rune verify`` found after a run; ``lost_logs``: spaces of a run whose logs
were not collected (a killed robot's included); ``journal``: a digest of every run's journal
without its wall times (the same seed, the same journal). Exit 1 if anything leaked, a log
was lost, a fault failed, or a run other than the last failed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

from rune_master.results.files import read_faults

ROOT = Path(__file__).resolve().parents[2]
RUNE = ROOT / ".venv" / "bin" / "rune"
#: (scenario, runs); the last run of all ends with the Map Manager killed.
PLAN = (("scenario3", 2), ("scenario4", 2))
SLOT_S = 6.0  # one fault per slot of emulated time: none overlaps the next
FIRST_S = 3.0


def robots_of(folder: Path) -> list[str]:
    from rune_master.definitions import load_experiment

    experiment = load_experiment(folder / "scenario.yaml", folder / "experiment.rune")
    return [s.name for s in experiment.definition.robots]


def draw_faults(rng: np.random.Generator, robots: list[str], kill_map_manager: bool
                ) -> list[dict]:
    """Eight faults of every kind in slots of their own, in a seeded order; then a pause of
    the robot killed (skipped); in the last run the Map Manager killed and one more (skipped)."""
    def robot() -> str:
        return str(rng.choice(robots))

    def pair() -> tuple[str, str]:
        a, b = rng.choice(len(robots), 2, replace=False)
        return robots[int(a)], robots[int(b)]

    half = [str(r) for r in rng.permutation(robots)[: len(robots) // 2]]
    victim = robot()
    field, value = [("loss", 1.0), ("delay_ms", 50.0), ("jitter_ms", 10.0),
                    ("bandwidth_bps", 2e5)][int(rng.integers(4))]
    src, dst = pair()
    kinds = [
        {"kill": victim},
        {"for_s": 1.5, "pause": robot()},  # wall seconds, well under the barrier timeout
        {"for_s": 4, "partition": [half]},
        {"for_s": 4, "isolate": robot()},
        {"for_s": 4, "link": {"src": src, "dst": dst, field: value, "both": True}},
        {"for_s": 4, "isolate": robot()},
        {"for_s": 4, "link": dict(zip(("src", "dst"), pair(), strict=True), loss=0.5)},
        {"every_s": SLOT_S, "count": 2, "kill": {"random": 1, "seed": int(rng.integers(1 << 16))}},
    ]
    order = [*rng.permutation(len(kinds) - 1).tolist(), len(kinds) - 1]  # repeats go last
    faults = [{"at_s": FIRST_S + SLOT_S * slot, **kinds[k]} for slot, k in enumerate(order)]
    # the killed robot is out of the run by then: this one is skipped, not an error
    faults.append({"at_s": FIRST_S + SLOT_S * (len(kinds) + 1), "for_s": 1.0, "pause": victim})
    if kill_map_manager:  # and what comes after the Map Manager is gone is skipped too
        end = FIRST_S + SLOT_S * (len(kinds) + 2)
        faults += [{"at_s": end, "kill": "map_manager"},
                   {"at_s": end + SLOT_S, "for_s": 2, "isolate": robot()}]
    return faults


def prepare(scenario: str, faults: list[dict], into: Path) -> Path:
    folder = into / f"{scenario}-faults"
    shutil.copytree(ROOT / "scenarios" / scenario, folder)
    text = (folder / "scenario.yaml").read_text()
    (folder / "scenario.yaml").write_text(
        text + "\n" + yaml.safe_dump({"faults": faults}, default_flow_style=None, sort_keys=False))
    return folder


def lost_logs(results: Path) -> list[str]:
    meta = json.loads((results / "run.json").read_text())
    logs = results / "logs" / meta["experiment"]
    spaces = [s for node in (meta.get("placement") or {}).values() for s in node]
    return [s for s in spaces if not list((logs / s).glob("*.jsonl"))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--results", type=Path, default=ROOT / "results" / "faults")
    args = ap.parse_args()
    args.results.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    totals = dict.fromkeys(("runs", "injected", "applied", "healed", "skipped", "leaked",
                            "lost_logs", "collisions", "failed"), 0)
    digest = hashlib.sha256()
    bad = []
    runs = [(name, i) for name, n in PLAN for i in range(n)]
    with tempfile.TemporaryDirectory(prefix="rune-faults-") as tmp:
        for r, (name, i) in enumerate(runs):
            last = r == len(runs) - 1
            robots = robots_of(ROOT / "scenarios" / name)
            faults = draw_faults(rng, robots, kill_map_manager=last)
            folder = prepare(name, faults, Path(tmp) / str(r))
            before = set(args.results.glob("*"))
            cmd = [str(RUNE), "run", str(folder), "--mode", "fast", "--results",
                   str(args.results)]
            print(f"# run {r + 1}/{len(runs)}: {' '.join(cmd)}", flush=True)
            status = subprocess.run(cmd, cwd=ROOT).returncode
            (results,) = sorted(set(args.results.glob("*")) - before)
            verify = subprocess.run([str(RUNE), "verify"], cwd=ROOT, capture_output=True,
                                    text=True)
            leaked = 0 if verify.returncode == 0 else max(1, len(verify.stdout.splitlines()) - 1)
            journal, _ = read_faults(results)
            summary = json.loads((results / "summary.json").read_text())
            last_outcome = {e["fault"]: e["outcome"] for e in journal}
            counts = {o: sum(1 for e in journal if e["outcome"] == o)
                      for o in ("applied", "healed", "skipped", "failed")}
            lost = lost_logs(results)
            for e in journal:
                digest.update(json.dumps({k: e[k] for k in ("fault", "outcome", "step",
                                                            "targets")}).encode())
            totals["runs"] += 1
            totals["injected"] += len(last_outcome)
            for o, n in counts.items():
                totals[o] += n
            totals["leaked"] += leaked
            totals["lost_logs"] += len(lost)
            totals["collisions"] += int(summary.get("collisions") or 0)
            print(f"faults-run: scenario={name} run={i + 1} exit={status} "
                  f"state={summary.get('state')} injected={len(last_outcome)} "
                  f"applied={counts['applied']} healed={counts['healed']} "
                  f"skipped={counts['skipped']} failed={counts['failed']} "
                  f"arrived={summary.get('arrived')}/{summary.get('robot_count')} "
                  f"collisions={summary.get('collisions')} leaked={leaked} "
                  f"lost_logs={','.join(lost) or 0} results={results}", flush=True)
            if leaked or lost or counts["failed"] or (status != 0 and not last):
                bad.append(f"run {r + 1} ({name})")
            if leaked:
                print(verify.stdout, flush=True)
                subprocess.run([str(RUNE), "down"], cwd=ROOT)
    print("faults: " + " ".join(f"{k}={v}" for k, v in totals.items())
          + f" seed={args.seed} journal={digest.hexdigest()[:16]}", flush=True)
    if bad:
        print(f"faults: not clean: {', '.join(bad)}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
