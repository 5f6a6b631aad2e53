"""The per-receiver medium under load: ``make bench-manet``.

Three measurements, each on the real thing:

1. **Relay** (kernel tier): three namespaces on a bridge with the medium, A → C routed through
   B by static routes, hop delays 10, 15, 15 and 10 ms: the measured RTT's median against the
   hops' sum (50 ms). ``relay_rtt_err_pct``.
2. **Scenario 5 in real time with the sender-side shaper** (today's unicast-only one): its
   step's ΔQ-and-shaper time, p95 (summary ``profile.shape_ms``).
3. **The same with the medium and hellos**: scenario 5's files plus ``network: {medium:
   per_receiver, hello_hz: HZ}``, so every one of the 100 robots broadcasts a 100-byte hello
   each second beside scenario 5's unicast traffic, each copy shaped per receiver. Its overrun
   steps, its shaper step p95, the user-space scheduler's CPU per step (the process's own
   counters, sampled while it runs), and the watched pair's hellos heard against the model's
   loss (summary ``hellos.watched.err_pct``).

Last line::

    manet: robots=100 hello_hz=1 overrun_pct=… shaper_step_ms_p95=… unicast_shaper_step_ms_p95=…
           shaping_cpu_ms_per_step=… relay_rtt_err_pct=… bcast_loss_err_pct=…

Bars (the issue's): overrun ≤ 1 %, shaper step p95 ≤ 1.5 × the unicast one, errors ≤ 5 %.
Run it on a quiet machine: it is two real-time runs of 100 robots (about ten minutes).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "support"))
RUNE = ROOT / ".venv" / "bin" / "rune"
SCENARIO = "scenario5"
HOPS_MS = ((0, 1, 10.0), (1, 2, 15.0), (2, 1, 15.0), (1, 0, 10.0))
TICK = os.sysconf("SC_CLK_TCK")


def relay_rtt_err_pct() -> float:
    import measure as m
    import numpy as np
    from netnslab import NetnsLab

    from channel.deltaq import DeltaQMatrix
    from channel.netns import LocalNetns
    from channel.shaper.medium import MediumShaper

    with NetnsLab(f"bm{uuid.uuid4().hex[:5]}", 3) as lab:
        medium = MediumShaper(LocalNetns(f"/run/netns/{lab.bridge_netns}"))
        try:
            for node in lab.nodes:
                medium.attach(node.name, node.ns, node.ifname, {})
            loss, delay = np.ones((3, 3)), np.zeros((3, 3))
            for s, r, d in HOPS_MS:
                loss[s, r], delay[s, r] = 0.0, d
            names = tuple(n.name for n in lab.nodes)
            medium.apply_matrix(DeltaQMatrix(names, loss, delay, np.zeros((3, 3)),
                                             np.full((3, 3), 50e6), np.ones((3, 3), bool)))
            medium.flush()
            a, b, c = lab.nodes
            for node in lab.nodes:
                subprocess.run(["ip", "netns", "exec", node.netns, "sysctl", "-qw",
                                "net.ipv4.conf.all.send_redirects=0",
                                f"net.ipv4.conf.{node.ifname}.send_redirects=0",
                                "net.ipv4.conf.all.accept_redirects=0"], check=True)
            subprocess.run(["ip", "netns", "exec", b.netns, "sysctl", "-qw",
                            "net.ipv4.ip_forward=1"], check=True)
            for src, dst in ((a, c), (c, a)):
                subprocess.run(["ip", "netns", "exec", src.netns, "ip", "route", "add",
                                f"{dst.ip}/32", "via", b.ip], check=True)
            sock = m.icmp_socket(a.netns_path)
            try:
                result = m.icmp_rtt_probe(sock, c.ip, count=1000, interval_s=0.004)
            finally:
                sock.close()
        finally:
            medium.close()
    want = sum(d for _, _, d in HOPS_MS)
    rtts = sorted(result.rtt_ms.values())
    p50 = rtts[len(rtts) // 2]
    print(f"# relay: rtt p50 {p50:.2f} ms over {len(rtts)}/{result.sent} (want {want})",
          flush=True)
    return round(100.0 * abs(p50 - want) / want, 2)


class SchedulerCpu:
    """The user-space scheduler's CPU (utime + stime), sampled until the run ends."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        seen: dict[int, float] = {}
        while not self._stop.wait(0.5):
            for pid in os.listdir("/proc"):
                if not pid.isdigit():
                    continue
                try:
                    cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
                    if b"channel.shaper.scheduler" not in cmd:
                        continue
                    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                except OSError:
                    continue
                seen[int(pid)] = (int(fields[11]) + int(fields[12])) / TICK
            self.seconds = sum(seen.values())

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return self.seconds


def run_one(folder: Path, results: Path, label: str, extra: list[str]) -> dict:
    before = set(results.glob(f"{folder.name}-*"))
    cmd = [str(RUNE), "run", str(folder), "--mode", "realtime", "--algorithm", "2",
           "--results", str(results), *extra]
    print(f"# {label}: {' '.join(cmd)}", flush=True)
    cpu = SchedulerCpu()
    status = subprocess.run(cmd, cwd=ROOT).returncode
    scheduler_s = cpu.stop()
    found = sorted(set(results.glob(f"{folder.name}-*")) - before)
    if not found or not (found[-1] / "summary.json").exists():
        raise SystemExit(f"bench-manet: {label}: exit {status}, no summary")
    s = json.loads((found[-1] / "summary.json").read_text())
    s["scheduler_s"] = scheduler_s
    s["folder"] = str(found[-1])
    return s


def with_medium(results: Path, hello_hz: float) -> Path:
    """Scenario 5's two files, the network section added, in a folder of the results."""
    folder = results / f"{SCENARIO}-manet"
    if folder.exists():
        shutil.rmtree(folder)
    shutil.copytree(ROOT / "scenarios" / SCENARIO, folder)
    yaml = folder / "scenario.yaml"
    text = yaml.read_text().replace(f"name: {SCENARIO}\n", f"name: {SCENARIO}-manet\n")
    yaml.write_text(text + f"\nnetwork:\n  medium: per_receiver\n  hello_hz: {hello_hz}\n")
    return folder


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hello-hz", type=float, default=1.0)
    ap.add_argument("--results", default=str(ROOT / "results" / "bench-manet"))
    args = ap.parse_args(argv)
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    relay = relay_rtt_err_pct()
    unicast = run_one(ROOT / "scenarios" / SCENARIO, results, "unicast-only shaper", [])
    manet = run_one(with_medium(results, args.hello_hz), results, "medium + hellos", [])
    for label, s in (("unicast", unicast), ("medium", manet)):
        print(f"# {label}: {s['folder']}: steps={s['steps']} overruns={s['overrun_steps']} "
              f"arrived={s['arrived']}/{s['robot_count']} collisions={s['collisions']} "
              f"shape_ms={s['profile']['shape_ms']} hellos={s.get('hellos')}", flush=True)
    steps = manet["steps"] or 1
    watched = (manet.get("hellos") or {}).get("watched") or {}
    fields = {
        "robots": manet["robot_count"], "hello_hz": f"{args.hello_hz:g}",
        "overrun_pct": round(100.0 * manet["overrun_steps"] / steps, 2),
        "shaper_step_ms_p95": manet["profile"]["shape_ms"]["p95"],
        "unicast_shaper_step_ms_p95": unicast["profile"]["shape_ms"]["p95"],
        "shaping_cpu_ms_per_step": round(1e3 * manet["scheduler_s"] / steps, 3),
        "relay_rtt_err_pct": relay,
        "bcast_loss_err_pct": watched.get("err_pct"),
    }
    print("manet: " + " ".join(f"{k}={v}" for k, v in fields.items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
