"""Kernel tier: the capture's two taps on real packets through both kinds of shaper.

A lab of namespaces on a bridge (``NetnsLab``), one pair shaped to 30 % loss and 20 ms; n0
sends datagrams to n1 and counts them, n1 counts what it receives. The capture (a sent tap on
n0, a delivered tap on n1, both taps on n2) must hold exactly what the two programs counted,
tshark must read the file, and the loss and one-way delay measured from the packets must be
the pair's: the loss in the binomial 99 % interval, the median delay within the shaper tests'
tolerance (10 % + 1 ms; module docstring of test_shaper_kernel.py says why the median). On
the sender-side backends the sent tap's packets are stamped as the capture reads them (the
kernel stamps nothing on the way out), so only the medium's delays have a floor to check.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import measure as m
import numpy as np
import pytest
from netnslab import NetnsLab

from channel.capture import pcapng
from channel.capture.capture import DELIVERED, SENT, Capture
from channel.capture.fidelity import pair_counts
from channel.capture.taps import open_taps
from channel.deltaq import DeltaQMatrix
from channel.netns import LocalNetns
from channel.shaper import BACKENDS, probe_backend
from channel.shaper.medium import MediumShaper
from channel.shaper.nfqueue import SchedulerClient

pytestmark = [pytest.mark.root, pytest.mark.usefixtures("root_user")]

PORT = 9600
COUNT = 700
INTERVAL_S = 0.003
LOSS, DELAY_MS = 0.30, 20.0


def shaper_of(kind: str, lab: NetnsLab):
    if kind == "medium":
        return MediumShaper(LocalNetns(f"/run/netns/{lab.bridge_netns}"),
                            scheduler=lambda: SchedulerClient(seed=11))
    return BACKENDS.create(probe_backend())


@pytest.fixture
def lab() -> Iterator[NetnsLab]:
    with NetnsLab(f"cp{uuid.uuid4().hex[:5]}", 3) as made:
        yield made


def step_matrix(lab: NetnsLab) -> DeltaQMatrix:
    names = tuple(n.name for n in lab.nodes)
    k = len(names)
    loss, delay = np.zeros((k, k)), np.full((k, k), 1.0)
    loss[0, 1], delay[0, 1] = LOSS, DELAY_MS
    return DeltaQMatrix(names, loss, delay, np.zeros((k, k)), np.full((k, k), 50e6),
                        ~np.eye(k, dtype=bool))


@pytest.mark.parametrize("kind", ["sender-side", "medium"])
def test_the_taps_hold_what_was_sent_and_received_and_measure_the_pair(
        lab: NetnsLab, kind: str, tmp_path: Path) -> None:
    shaper = shaper_of(kind, lab)
    capture = None
    try:
        for me in lab.nodes:
            shaper.attach(me.name, me.ns, me.ifname,
                          {o.name: o.ip for o in lab.nodes if o is not me})
        shaper.apply_matrix(step_matrix(lab))
        shaper.flush()
        warm_up(lab)  # n0 has resolved n1 and the pair passes, before anything is counted
        capture = Capture(tmp_path / "capture.pcapng", snaplen=128)
        wanted = {"n0": (SENT,), "n1": (DELIVERED,), "n2": (SENT, DELIVERED)}
        for node in lab.nodes:
            for tap_kind, tap, link_type in open_taps(shaper, node.name, node.ns, node.ifname,
                                                      wanted[node.name], 128):
                capture.add(node.name, tap_kind, tap, link_type)
        capture.stamp(1, 0.25)
        sink = m.Sink(m.udp_socket(lab.nodes[1].netns_path, lab.nodes[1].ip, PORT)).start()
        tx = m.udp_socket(lab.nodes[0].netns_path, lab.nodes[0].ip, PORT + 1)
        for seq in range(COUNT):
            tx.sendto(seq.to_bytes(4, "big") + b"\x5a" * 60, (lab.nodes[1].ip, PORT))
            time.sleep(INTERVAL_S)
        time.sleep(0.3)  # the last ones through their 20 ms
        tx.close()
        sink.stop()
        capture.close()
        stats = capture.stats()
        capture = None
    finally:
        if capture is not None:
            capture.close()
        shaper.close()
    path = tmp_path / "capture.pcapng"
    packets = pcapng.read(path.read_bytes())
    ours = [p for p in packets if _udp_port(p) == PORT]
    sent = [p for p in ours if p.interface == "n0:sent"]
    delivered = [p for p in ours if p.interface == "n1:delivered"]
    assert len(sent) == COUNT, "the sent tap holds every datagram n0 sent"
    assert len(delivered) == sink.packets, "the delivered tap holds what n1 received"
    assert all(p.comment == "step=1 t=0.250" for p in ours)
    assert not [p for p in ours if p.interface.startswith("n2")], "n2 neither sent nor got it"
    counts = pair_counts(ours, {n.name: n.ip for n in lab.nodes}, [("n0", "n1")])
    pair = counts[("n0", "n1")].summary({1: (LOSS, DELAY_MS)})
    lo, hi = m.binomial_acceptance(COUNT, LOSS)
    delay = pair["delay_ms"]
    print(f"\n{kind}: capture {stats['packets']} packets; pair n0→n1 sent {pair['sent']} "
          f"lost {pair['lost']} (99 % interval {lo}..{hi}); one-way delay ms "
          f"p5={delay['p5']} median={delay['median']} p95={delay['p95']} (model {DELAY_MS})")
    assert (pair["sent"], pair["delivered"]) == (COUNT, sink.packets)
    assert lo <= pair["lost"] <= hi
    assert abs(delay["median"] - DELAY_MS) <= 0.10 * DELAY_MS + 1.0
    if kind == "medium":  # both taps kernel-stamped (the sender-side sent tap is not: taps.py)
        assert delay["p5"] >= DELAY_MS - (0.10 * DELAY_MS + 1.0), "nothing arrives early"
    assert pair["model"]["loss"] == LOSS and pair["model"]["delay_ms"] == DELAY_MS
    tshark = shutil.which("tshark")
    assert tshark, "tshark missing: host/setup.sh installs Debian's"
    names = subprocess.run([tshark, "-r", str(path), "-T", "fields", "-e",
                            "frame.interface_name", "-Y", f"udp.dstport == {PORT}"],
                           capture_output=True, text=True, check=True).stdout.split()
    assert names.count("n0:sent") == COUNT and names.count("n1:delivered") == sink.packets


def warm_up(lab: NetnsLab, timeout_s: float = 5.0) -> None:
    """Datagrams n0 → n1 on another port until one arrives: ARP resolved, the pair open."""
    rx = m.udp_socket(lab.nodes[1].netns_path, lab.nodes[1].ip, PORT + 2)
    tx = m.udp_socket(lab.nodes[0].netns_path, lab.nodes[0].ip, PORT + 3)
    rx.settimeout(0.1)
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            tx.sendto(b"warm-up", (lab.nodes[1].ip, PORT + 2))
            try:
                rx.recv(64)
                return
            except TimeoutError:
                assert time.monotonic() < deadline, \
                    f"nothing from n0 reached n1 in {timeout_s:g} s (ARP or the pair's shaping)"
    finally:
        rx.close()
        tx.close()


def _udp_port(p: pcapng.Packet) -> int | None:
    data = p.data if p.link_type == pcapng.LINKTYPE_RAW else p.data[14:]
    if len(data) < 24 or data[9] != socket.IPPROTO_UDP:
        return None
    return int.from_bytes(data[22:24], "big")
