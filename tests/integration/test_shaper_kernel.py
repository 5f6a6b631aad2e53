"""Kernel tier: real packets through the shaper between network namespaces on a bridge.

Each test builds its own namespaces (``NetnsLab``) and removes them, shaper first. Fidelity
is measured on packets (UDP probes and a UDP stream), never by reading configuration back.
The backend is the one this kernel supports (``probe_backend()``; nfqueue on machines
without sch_netem).

Timing noise: these machines are VMs whose vCPUs the host steals (a third of the time was
measured in /proc/stat while other agents ran; a SCHED_FIFO ``select`` for 3 ms then oversleeps
p50 0.03 ms but p95 6 ms). The scheduler runs SCHED_FIFO, and the RTT probe is ICMP (the
receiving kernel answers) with kernel receive timestamps, so no user-space echo and no
receiver wake-up is in the number; what remains is the host's. So the RTT checks use the
median and the 5th percentile (nothing may arrive early); the tail is printed, not asserted.

Reproduce the numbers: ``.venv/bin/pytest -s -m root tests/integration/test_shaper_kernel.py``
(``-s`` prints the measurements).
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import threading
import time
import uuid
from collections.abc import Iterator

import measure as m
import pytest
from netnslab import NetnsLab

from channel.deltaq import NO_LINK, DeltaQ
from channel.shaper import BACKENDS, NetemShaper, NfqueueShaper, ShaperError, probe_backend
from channel.shaper.base import KernelShaper

pytestmark = [pytest.mark.root, pytest.mark.usefixtures("root_user")]

PORT = 9000


def dq(delay: float, loss: float = 0.0, bw: float = 50e6, jitter: float = 0.0) -> DeltaQ:
    return DeltaQ(loss=loss, delay_ms=delay, jitter_ms=jitter, bandwidth_bps=bw)


@pytest.fixture
def lab() -> Iterator[NetnsLab]:
    with NetnsLab(f"sh{uuid.uuid4().hex[:5]}", 3) as made:
        yield made


@pytest.fixture
def shaper(lab: NetnsLab) -> Iterator[KernelShaper]:
    made = BACKENDS.create(probe_backend())
    assert isinstance(made, KernelShaper)
    try:
        for me in lab.nodes:
            peers = {o.name: o.ip for o in lab.nodes if o is not me}
            made.attach(me.name, me.ns, me.ifname, peers)
        yield made
    finally:
        made.close()


def snapshot(netns: str) -> dict[str, str]:
    """What a shaper could leave behind in a netns: qdiscs, classes, filters, nft, iptables."""
    commands = {
        "qdisc": "tc qdisc show",
        "class": "tc class show dev exp0",
        "filter": "tc filter show dev exp0",
        "nft": "nft list ruleset",
        "iptables": "iptables-save | grep -v '^#'",
    }
    out = {}
    for key, cmd in commands.items():
        proc = subprocess.run(
            ["ip", "netns", "exec", netns, "sh", "-c", cmd], capture_output=True, text=True
        )
        out[key] = proc.stdout
    return out


def client(lab: NetnsLab, index: int, port: int = PORT + 1) -> socket.socket:
    node = lab.nodes[index]
    return m.udp_socket(node.netns_path, node.ip, port, broadcast=True)


def tolerance_ms(round_trip_ms: float) -> float:
    return 0.10 * round_trip_ms + 1.0


def test_probe_agrees_with_the_kernel(lab: NetnsLab) -> None:
    ns = lab.nodes[0].netns
    proc = subprocess.run(
        ["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "lo", "root", "netem"],
        capture_output=True,
    )
    assert probe_backend() == ("netem" if proc.returncode == 0 else "nfqueue")


def test_teardown_leaves_the_netns_as_it_was(lab: NetnsLab) -> None:
    node = lab.nodes[0]
    before = snapshot(node.netns)
    shaper = BACKENDS.create(probe_backend())
    shaper.attach(node.name, node.ns, node.ifname, {"n1": lab.nodes[1].ip})
    shaper.apply(node.name, {"n1": dq(5.0, loss=0.01, bw=3e6)})
    during = snapshot(node.netns)
    assert during["qdisc"] != before["qdisc"] and "rune-shaper" in during["nft"]
    shaper.close()
    assert snapshot(node.netns) == before


def test_failed_attach_leaves_the_netns_as_it_was(lab: NetnsLab) -> None:
    if probe_backend() == "netem":
        pytest.skip("this kernel has netem; the failure path is tested on kernels without it")
    node = lab.nodes[0]
    before = snapshot(node.netns)
    with pytest.raises(ShaperError, match="netem"):
        NetemShaper().attach(node.name, node.ns, node.ifname, {"n1": lab.nodes[1].ip})
    assert snapshot(node.netns) == before


def test_rtt_and_loss_match_the_configured_pair(lab: NetnsLab, shaper: KernelShaper) -> None:
    shaper.apply("n0", {"n1": dq(20.0, loss=0.10, bw=2e6)})
    shaper.apply("n1", {"n0": dq(20.0, loss=0.0, bw=2e6)})
    shaper.flush()
    sock = m.icmp_socket(lab.nodes[0].netns_path)
    try:
        result = m.icmp_rtt_probe(sock, lab.nodes[1].ip, count=1200, interval_s=0.003)
    finally:
        sock.close()
    rtts = sorted(result.rtt_ms.values())
    lost = result.sent - result.received
    lo, hi = m.binomial_acceptance(result.sent, 0.10)
    p5, p50, p95 = (rtts[int(q * (len(rtts) - 1))] for q in (0.05, 0.5, 0.95))
    print(f"\nrtt ms p5={p5:.2f} p50={p50:.2f} p95={p95:.2f} (want 40±{tolerance_ms(40):.1f}); "
          f"lost {lost}/{result.sent} (99% interval {lo}..{hi})")  # fmt: skip
    # The median is the check; the tail carries this VM's CPU steal (see the module docstring).
    assert abs(p50 - 40.0) <= tolerance_ms(40.0)
    assert p5 >= 40.0 - tolerance_ms(40.0)  # nothing arrives early
    assert lo <= lost <= hi


def test_udp_throughput_matches_the_configured_rate(lab: NetnsLab, shaper: KernelShaper) -> None:
    rate, payload = 2e6, 1200
    shaper.apply("n0", {"n1": dq(20.0, loss=0.10, bw=rate)})
    shaper.flush()
    sink = m.Sink(m.udp_socket(lab.nodes[1].netns_path, lab.nodes[1].ip, PORT)).start()
    sock = client(lab, 0)
    try:
        start = time.monotonic()
        m.udp_blast(
            sock, (lab.nodes[1].ip, PORT), rate_bps=2 * rate, payload=payload, duration_s=3.0
        )
        time.sleep(0.2)
    finally:
        sink.stop()
        sock.close()
    goodput = m.throughput_bps(sink.arrivals, start + 0.5, start + 3.0)
    on_wire = goodput * (payload + 42) / payload  # HTB meters whole frames: + UDP/IP/Ethernet
    print(f"\nthroughput {on_wire / 1e6:.3f} Mbit/s on the wire, goodput {goodput / 1e6:.3f} "
          f"(configured {rate / 1e6:.1f} Mbit/s, offered {2 * rate / 1e6:.1f})")  # fmt: skip
    assert abs(on_wire - rate) <= 0.15 * rate


def probe_in_thread(
    sock: socket.socket, dst: str, out: dict[str, m.RttResult], key: str
) -> threading.Thread:
    def run() -> None:
        out[key] = m.icmp_rtt_probe(sock, dst, count=200, interval_s=0.005)

    thread = threading.Thread(target=run)
    thread.start()
    return thread


def test_two_peers_of_one_sender_get_different_dq(lab: NetnsLab, shaper: KernelShaper) -> None:
    shaper.apply("n0", {"n1": dq(10.0), "n2": dq(40.0)})
    shaper.apply("n1", {"n0": dq(0.0)})
    shaper.apply("n2", {"n0": dq(0.0)})
    shaper.flush()
    socks = [m.icmp_socket(lab.nodes[0].netns_path) for _ in range(2)]
    results: dict[str, m.RttResult] = {}
    try:
        threads = [
            probe_in_thread(socks[0], lab.nodes[1].ip, results, "n1"),
            probe_in_thread(socks[1], lab.nodes[2].ip, results, "n2"),
        ]
        for thread in threads:
            thread.join(timeout=10)
    finally:
        for sock in socks:
            sock.close()
    print(f"\nn0→n1 p50 {results['n1'].median_ms():.2f} ms (want 10), "
          f"n0→n2 p50 {results['n2'].median_ms():.2f} ms (want 40)")  # fmt: skip
    assert abs(results["n1"].median_ms() - 10.0) <= tolerance_ms(10.0)
    assert abs(results["n2"].median_ms() - 40.0) <= tolerance_ms(40.0)


def test_a_change_takes_effect_within_one_step(lab: NetnsLab, shaper: KernelShaper) -> None:
    shaper.apply("n0", {"n1": dq(20.0)})
    shaper.apply("n1", {"n0": dq(0.0)})
    shaper.flush()
    sock = m.icmp_socket(lab.nodes[0].netns_path)
    applied_at: list[float] = []

    def change(seq: int) -> None:
        if seq == 100:
            applied_at.append(time.time())  # the probe's clock
            shaper.apply("n0", {"n1": dq(60.0)})

    try:
        result = m.icmp_rtt_probe(sock, lab.nodes[1].ip, 300, 0.005, on_sent=change)
    finally:
        sock.close()
    (t_apply,) = applied_at
    old = [s for s, rtt in result.rtt_ms.items() if rtt < 40.0 and result.send_time[s] > t_apply]
    lag = max((result.send_time[s] - t_apply for s in old), default=0.0)
    late = [rtt for s, rtt in result.rtt_ms.items() if result.send_time[s] > t_apply + 0.25]
    print(f"\nchange in effect {lag * 1e3:.1f} ms after apply(); then p50 "
          f"{sorted(late)[len(late) // 2]:.2f} ms (want 60)")  # fmt: skip
    assert lag < 0.25
    within = [abs(rtt - 60.0) <= tolerance_ms(60.0) for rtt in late]
    assert sorted(late)[len(late) // 2] == pytest.approx(60.0, abs=tolerance_ms(60.0))
    assert sum(within) >= 0.8 * len(within)
    assert min(late) >= 60.0 - tolerance_ms(60.0)


def test_a_cut_pair_passes_nothing(lab: NetnsLab, shaper: KernelShaper) -> None:
    shaper.apply("n0", {"n1": NO_LINK, "n2": dq(1.0)})
    shaper.flush()
    cut = m.Sink(m.udp_socket(lab.nodes[1].netns_path, lab.nodes[1].ip, PORT)).start()
    live = m.Sink(m.udp_socket(lab.nodes[2].netns_path, lab.nodes[2].ip, PORT)).start()
    sock = client(lab, 0)
    try:
        for _ in range(200):
            sock.sendto(b"x" * 100, (lab.nodes[1].ip, PORT))
            sock.sendto(b"x" * 100, (lab.nodes[2].ip, PORT))
            time.sleep(0.001)
        time.sleep(0.2)
    finally:
        cut.stop()
        live.stop()
        sock.close()
    assert cut.packets == 0
    assert live.packets == 200


def send_group_traffic(lab: NetnsLab, sock: socket.socket) -> None:
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(lab.nodes[0].ip))
    for _ in range(20):
        for dst in (lab.broadcast, "255.255.255.255", "224.0.0.1"):
            # a frame netfilter drops on output fails the sender's call with EPERM
            with contextlib.suppress(PermissionError):
                sock.sendto(b"to-all", (dst, PORT))
    time.sleep(0.2)


def test_broadcast_multicast_and_non_peers_are_dropped(lab: NetnsLab) -> None:
    n0, n1, n2 = lab.nodes
    sink = m.Sink(m.udp_socket(n1.netns_path, "0.0.0.0", PORT)).start()
    other = m.Sink(m.udp_socket(n2.netns_path, n2.ip, PORT)).start()
    sock = client(lab, 0)
    shaper = BACKENDS.create(probe_backend())
    try:
        send_group_traffic(lab, sock)
        unshaped = sink.packets
        shaper.attach("n0", n0.ns, n0.ifname, {"n1": n1.ip})  # n2 is not a peer
        shaper.apply("n0", {"n1": dq(1.0)})
        shaper.flush()
        send_group_traffic(lab, sock)
        shaped = sink.packets - unshaped
        for _ in range(20):
            sock.sendto(b"unicast", (n1.ip, PORT))
            with contextlib.suppress(PermissionError):  # dropped on output: EPERM
                sock.sendto(b"unicast", (n2.ip, PORT))
        time.sleep(0.2)
    finally:
        shaper.close()
        sink.stop()
        other.stop()
        sock.close()
    print(f"\nbroadcast/multicast received: {unshaped} unshaped, {shaped} shaped")
    assert unshaped >= 40  # the control: without the shaper they do arrive
    assert shaped == 0
    assert sink.packets - unshaped == 20  # unicast to the peer still flows (ARP works)
    assert other.packets == 0  # unicast to a non-peer does not


def test_a_refused_step_change_raises_and_names_the_peer(lab: NetnsLab) -> None:
    node = lab.nodes[0]
    shaper = BACKENDS.create(probe_backend())
    try:
        shaper.attach(node.name, node.ns, node.ifname, {"n1": lab.nodes[1].ip})
        shaper.apply(node.name, {"n1": dq(5.0, bw=2e6)})
        # someone removes the shaper's qdisc behind its back: the next change must fail loudly
        subprocess.run(
            ["ip", "netns", "exec", node.netns, "tc", "qdisc", "del", "dev", "exp0", "root"],
            check=True,
        )
        with pytest.raises(ShaperError, match="peer n1"):
            shaper.apply(node.name, {"n1": dq(5.0, bw=4e6)})
    finally:
        shaper.close()


def test_a_dead_scheduler_fails_loudly_and_closed(lab: NetnsLab) -> None:
    if probe_backend() != "nfqueue":
        pytest.skip("the user-space scheduler is the nfqueue backend's")
    n0, n1 = lab.nodes[0], lab.nodes[1]
    shaper = BACKENDS.create("nfqueue")
    assert isinstance(shaper, NfqueueShaper)
    before = snapshot(n0.netns)
    live = m.Sink(m.udp_socket(n1.netns_path, n1.ip, PORT)).start()
    sock = client(lab, 0)
    try:
        shaper.attach(n0.name, n0.ns, n0.ifname, {"n1": n1.ip})
        shaper.apply(n0.name, {"n1": dq(1.0)})
        shaper.flush()
        shaper.scheduler.process.kill()  # the process this shaper started, by its handle
        shaper.scheduler.process.wait(timeout=5)
        for _ in range(20):
            with contextlib.suppress(OSError):
                sock.sendto(b"x", (n1.ip, PORT))
        time.sleep(0.2)
        with pytest.raises(ShaperError, match="scheduler"):
            shaper.apply(n0.name, {"n1": dq(2.0)})
            shaper.flush()
    finally:
        with contextlib.suppress(ShaperError):
            shaper.close()
        live.stop()
        sock.close()
    assert live.packets == 0  # no --queue-bypass: nothing leaks through unshaped
    assert snapshot(n0.netns) == before  # teardown still removes everything else
