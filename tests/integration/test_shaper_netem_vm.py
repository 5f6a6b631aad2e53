"""netem backend fidelity, in a QEMU VM whose kernel has sch_netem (``tests/vm/netemvm.py``).

These machines' kernel has no netem, so this tier boots Debian's stock kernel (host root over
9p, so this repository and .venv run unchanged) with the virtual ``icount`` clock: guest
timings are those of an unloaded machine whatever the host's load. One VM boot runs every
measurement (a boot costs about a minute under TCG) and prints them as JSON; the asserts run
here. Packets are real: ICMP probes (answered by the peer's kernel) and a UDP stream.

Reproduce: ``.venv/bin/pytest -s -m root tests/integration/test_shaper_netem_vm.py``
(needs ``bash tests/vm/build.sh`` once).
"""

from __future__ import annotations

import json

import pytest
from measure import binomial_acceptance

pytestmark = [pytest.mark.root, pytest.mark.slow, pytest.mark.usefixtures("root_user")]

SCRIPT = r"""
import json, socket, subprocess, sys, time
sys.path.insert(0, "tests/support")  # the guest runs in the repository, as the host does
from channel.deltaq import NO_LINK, DeltaQ
from channel.netns import LocalNetns
from channel.shaper import NetemShaper, probe_backend
import measure as m
from netnslab import NetnsLab

def snapshot(ns):
    cmd = "tc qdisc show; tc class show dev exp0; tc filter show dev exp0; nft list ruleset"
    return subprocess.run(["ip", "netns", "exec", ns, "sh", "-c", cmd], capture_output=True,
                          text=True).stdout

def rtt(sock, dst, count, interval):
    r = m.icmp_rtt_probe(sock, dst, count, interval)
    v = sorted(r.rtt_ms.values())
    return {"sent": r.sent, "received": r.received,
            "p5": v[len(v) // 20], "p50": v[len(v) // 2], "p95": v[len(v) * 95 // 100]}

out = {"probe": probe_backend()}
with NetnsLab("vmt", 4) as lab:
    n0, n1, n2, n3 = lab.nodes
    before = snapshot(n0.netns)
    # no command timeout: under the icount clock an idle guest (waiting on 9p) skips ahead
    # to the next timer, so a timeout would fire however quickly nft really finishes
    shaper = NetemShaper()
    try:
        for me in (n0, n1, n2):
            peers = {o.name: o.ip for o in (n0, n1, n2) if o is not me}
            shaper.attach(me.name, LocalNetns(me.netns_path, timeout_s=None), me.ifname, peers)
        shaper.apply("n0", {"n1": DeltaQ(0.10, 20.0, 0.0, 2e6), "n2": DeltaQ(0.0, 5.0, 0.0, 2e6)})
        shaper.apply("n1", {"n0": DeltaQ(0.0, 20.0, 0.0, 2e6)})
        shaper.apply("n2", {"n0": DeltaQ(0.0, 5.0, 0.0, 2e6)})
        icmp = m.icmp_socket(n0.netns_path)
        out["n1"] = rtt(icmp, n1.ip, 1200, 0.003)
        out["n2"] = rtt(icmp, n2.ip, 200, 0.005)
        shaper.apply("n0", {"n1": DeltaQ(0.0, 60.0, 0.0, 2e6)})
        out["changed"] = rtt(icmp, n1.ip, 100, 0.005)
        # UDP stream at twice the rate
        sink = m.Sink(m.udp_socket(n1.netns_path, n1.ip, 9000)).start()
        tx = m.udp_socket(n0.netns_path, n0.ip, 9001, broadcast=True)
        start = time.monotonic()
        m.udp_blast(tx, (n1.ip, 9000), rate_bps=4e6, payload=1200, duration_s=3.0)
        time.sleep(0.3)
        sink.stop()
        out["goodput_bps"] = m.throughput_bps(sink.arrivals, start + 0.5, start + 3.0)
        # cut pair, broadcast, multicast, non-peer
        shaper.apply("n0", {"n1": NO_LINK})
        sinks = {n.name: m.Sink(m.udp_socket(n.netns_path, "0.0.0.0", 9002)).start()
                 for n in (n1, n2, n3)}
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(n0.ip))
        for _ in range(20):
            for dst in (n1.ip, n3.ip, lab.broadcast, "255.255.255.255", "224.0.0.1", n2.ip):
                try:
                    tx.sendto(b"x", (dst, 9002))
                except PermissionError:
                    pass
        time.sleep(0.3)
        out["received"] = {name: s.packets for name, s in sinks.items()}
        for s in sinks.values():
            s.stop()
        tx.close()
        icmp.close()
    finally:
        shaper.close()
    out["teardown_clean"] = snapshot(n0.netns) == before
print(json.dumps(out))
"""


def test_netem_backend_fidelity_in_a_netem_kernel(netem_vm) -> None:
    netemvm = netem_vm
    result = netemvm.run_in_vm(SCRIPT, timeout_s=600, clock="icount")
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    print(f"\nnetem VM: {json.dumps(out)}")
    assert out["probe"] == "netem"
    n1 = out["n1"]
    lo, hi = binomial_acceptance(n1["sent"], 0.10)
    assert abs(n1["p50"] - 40.0) <= 5.0 and abs(n1["p95"] - 40.0) <= 5.0
    assert lo <= n1["sent"] - n1["received"] <= hi
    assert abs(out["n2"]["p50"] - 10.0) <= 2.0  # the other peer of the same sender
    assert abs(out["changed"]["p50"] - 80.0) <= 9.0  # a change applies at once
    on_wire = out["goodput_bps"] * 1242 / 1200
    assert abs(on_wire - 2e6) <= 0.15 * 2e6
    # n1 cut; n3 not a peer; broadcast/multicast dropped; only unicast to n2 arrives
    assert out["received"] == {"n1": 0, "n2": 20, "n3": 0}
    assert out["teardown_clean"]
