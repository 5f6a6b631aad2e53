"""Kernel tier: the per-receiver medium (``channel.shaper.medium``) with real frames.

Namespaces on a bridge (``NetnsLab``), the medium on that bridge in its own namespace, as the
master puts it on the experiment network's bridge on the host. What is measured is what
arrived: each receiver's count against the binomial interval of its own pair's loss (99 %
over a test's receivers together), one-way delays from kernel receive stamps, RTTs over a
relay. The tolerances are the
sender-side shaper tests' (``test_shaper_kernel.py``: 10 % + 1 ms on a median).

Reproduce the numbers: ``.venv/bin/pytest -s tests/integration/test_medium.py``.
"""

from __future__ import annotations

import socket
import struct
import subprocess
import threading
import time
import uuid
from collections.abc import Iterator

import measure as m
import numpy as np
import pytest
from netnslab import LabNode, NetnsLab

from channel.deltaq import DeltaQMatrix
from channel.netns import LocalNetns, entered_netns
from channel.shaper.medium import MediumShaper, medium_tables, remove_orphan_tables
from channel.shaper.nfqueue import SchedulerClient

pytestmark = [pytest.mark.root, pytest.mark.usefixtures("root_user")]

PORT = 9400
GROUP4 = "239.7.7.7"
GROUP6 = "ff02::1"  # all nodes, link-local: every IPv6 interface has joined it
COUNT = 600
INTERVAL_S = 0.002
#: Each count checked against its 99 % interval, family-wise over a test's checks (Bonferroni):
#: a correct medium fails a test once in a hundred runs, not once in eight.
CHECKS = 3
LEVEL = 1 - 0.01 / CHECKS


def tolerance_ms(ms: float) -> float:
    return 0.10 * ms + 1.0


def ip(lab: NetnsLab, *argv: str, node: LabNode | None = None) -> str:
    ns = lab.bridge_netns if node is None else node.netns
    done = subprocess.run(["ip", "netns", "exec", ns, *argv], capture_output=True, text=True,
                          timeout=30)
    assert done.returncode == 0, f"{argv}: {done.stderr}"
    return done.stdout


@pytest.fixture
def lab() -> Iterator[NetnsLab]:
    with NetnsLab(f"md{uuid.uuid4().hex[:5]}", 6) as made:
        yield made


@pytest.fixture
def medium(lab: NetnsLab) -> Iterator[MediumShaper]:
    made = MediumShaper(LocalNetns(f"/run/netns/{lab.bridge_netns}"),
                        scheduler=lambda: SchedulerClient(seed=7))
    try:
        for me in lab.nodes:
            made.attach(me.name, me.ns, me.ifname, {o.name: o.ip for o in lab.nodes if o is not me})
        yield made
    finally:
        made.close()


def matrix(lab: NetnsLab, pairs: dict[tuple[str, str], tuple[float, float]],
           no_conduit: tuple[tuple[str, str], ...] = ()) -> DeltaQMatrix:
    """(sender, receiver) → (loss, delay ms) for the pairs named; every other pair cut
    (loss 1); ``no_conduit`` pairs are unlinked, as the master marks a pair no CONDUIT joins."""
    names = tuple(n.name for n in lab.nodes)
    n = len(names)
    loss, delay = np.ones((n, n)), np.zeros((n, n))
    linked = np.ones((n, n), dtype=bool)
    for (s, r), (p, d) in pairs.items():
        loss[names.index(s), names.index(r)], delay[names.index(s), names.index(r)] = p, d
    for s, r in no_conduit:
        linked[names.index(s), names.index(r)] = False
        loss[names.index(s), names.index(r)] = 0.0  # the radio would connect it
    return DeltaQMatrix(names, loss, delay, np.zeros((n, n)), np.full((n, n), 50e6), linked)


class Receiver:
    """Counts datagrams on one node, with each one's one-way delay (kernel receive stamp
    minus the sender's CLOCK_REALTIME in the payload)."""

    def __init__(self, node: LabNode, family: int, group4: bool = False) -> None:
        with entered_netns(node.netns_path):
            self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.setsockopt(socket.SOL_SOCKET, m.SO_TIMESTAMPNS, 1)
        self.sock.bind(("::" if family == socket.AF_INET6 else "0.0.0.0", PORT))
        if group4:
            self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                                 socket.inet_aton(GROUP4) + socket.inet_aton(node.ip))
        self.sock.settimeout(0.05)
        self.delays_ms: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, ancillary, _, _ = self.sock.recvmsg(256, 64)
            except TimeoutError:
                continue
            stamp = next((d for _, t, d in ancillary if t == m.SO_TIMESTAMPNS), None)
            if data[:4] == b"rune" and stamp is not None:
                sec, nsec = struct.unpack("=qq", stamp[:16])
                (sent,) = struct.unpack("!d", data[4:12])
                self.delays_ms.append((sec + nsec / 1e9 - sent) * 1e3)

    def close(self) -> int:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()
        return len(self.delays_ms)


def send_from(node: LabNode, kind: str, lab: NetnsLab) -> None:
    family = socket.AF_INET6 if kind == "ipv6-link-local" else socket.AF_INET
    with entered_netns(node.netns_path):
        sock = socket.socket(family, socket.SOCK_DGRAM)
        index = socket.if_nametoindex(node.ifname)
    try:
        if kind == "ipv6-link-local":
            dst: tuple = (GROUP6, PORT, 0, index)
        elif kind == "ipv4-multicast":
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(node.ip))
            dst = (GROUP4, PORT)
        else:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_BINDTODEVICE, node.ifname.encode())
            dst = (lab.broadcast if kind == "subnet-broadcast" else "255.255.255.255", PORT)
        start = time.monotonic()
        for k in range(COUNT):
            pause = start + k * INTERVAL_S - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            sock.sendto(b"rune" + struct.pack("!d", time.time()) + b"\0" * 60, dst)
    finally:
        sock.close()


def wait_link_local(node: LabNode) -> None:
    """Until the node's IPv6 link-local address has passed duplicate address detection."""
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        shown = subprocess.run(["ip", "netns", "exec", node.netns, "ip", "-6", "addr", "show",
                                "dev", node.ifname, "scope", "link"],
                               capture_output=True, text=True).stdout
        if "inet6" in shown and "tentative" not in shown:
            return
        time.sleep(0.05)
    raise AssertionError(f"{node.name}: no IPv6 link-local address after 10 s")


RECEIVERS = {"n1": (0.10, 5.0), "n2": (0.30, 15.0), "n3": (0.50, 30.0)}


@pytest.mark.parametrize("kind", ["subnet-broadcast", "limited-broadcast", "ipv4-multicast",
                                  "ipv6-link-local"])
def test_one_frame_reaches_each_receiver_with_its_own_pairs_deltaq(
        lab: NetnsLab, medium: MediumShaper, kind: str) -> None:
    # n4 is out of range (cut); the radio would reach n5, but no CONDUIT joins n0 to it
    medium.apply_matrix(matrix(lab, {("n0", r): v for r, v in RECEIVERS.items()},
                               no_conduit=(("n0", "n5"),)))
    medium.flush()
    family = socket.AF_INET6 if kind == "ipv6-link-local" else socket.AF_INET
    if family == socket.AF_INET6:
        for node in lab.nodes:
            wait_link_local(node)
    receivers = {n.name: Receiver(n, family, group4=kind == "ipv4-multicast")
                 for n in lab.nodes[1:]}
    try:
        send_from(lab.nodes[0], kind, lab)
        time.sleep(0.3)  # the last datagrams' delay (30 ms) and the receivers' poll
    finally:
        got = {name: r.close() for name, r in receivers.items()}
    print(f"\n{kind}: received of {COUNT}: {got}")
    for name, (loss, delay) in RECEIVERS.items():
        lo, hi = m.binomial_acceptance(COUNT, 1 - loss, LEVEL)
        delays = sorted(receivers[name].delays_ms)
        p50 = delays[len(delays) // 2]
        print(f"  {name}: {got[name]} (interval {lo}..{hi}, 99 % over the three), delay p50 "
              f"{p50:.2f} ms "
              f"(want {delay}±{tolerance_ms(delay):.1f})")
        assert lo <= got[name] <= hi, name
        assert abs(p50 - delay) <= tolerance_ms(delay), name
        assert delays[len(delays) // 20] >= delay - tolerance_ms(delay), name  # none early
    assert got["n4"] == 0  # out of range
    assert got["n5"] == 0  # no CONDUIT


def routed(lab: NetnsLab, a: LabNode, relay: LabNode, c: LabNode) -> None:
    """A reaches C only through the relay: static host routes, forwarding on the relay, and no
    ICMP redirect (it would send A straight to C, which is out of range)."""
    for node in lab.nodes:
        ip(lab, "sysctl", "-qw", "net.ipv4.conf.all.accept_redirects=0",
           "net.ipv4.conf.all.send_redirects=0", f"net.ipv4.conf.{node.ifname}.send_redirects=0",
           node=node)
    ip(lab, "sysctl", "-qw", "net.ipv4.ip_forward=1", node=relay)
    ip(lab, "ip", "route", "add", f"{c.ip}/32", "via", relay.ip, node=a)
    ip(lab, "ip", "route", "add", f"{a.ip}/32", "via", relay.ip, node=c)


def ping(lab: NetnsLab, src: LabNode, dst: LabNode, count: int = 600) -> m.RttResult:
    sock = m.icmp_socket(src.netns_path)
    try:
        return m.icmp_rtt_probe(sock, dst.ip, count=count, interval_s=0.004)
    finally:
        sock.close()


def test_a_relayed_packet_is_shaped_hop_by_hop(lab: NetnsLab, medium: MediumShaper) -> None:
    a, b, c = lab.nodes[:3]
    hops = {("n0", "n1"): (0.10, 4.0), ("n1", "n2"): (0.20, 8.0),
            ("n2", "n1"): (0.0, 6.0), ("n1", "n0"): (0.0, 2.0)}
    medium.apply_matrix(matrix(lab, hops))  # n0 and n2 cannot hear each other
    medium.flush()
    routed(lab, a, b, c)
    snoop = Snoop(c, mac_of(lab, b))
    try:
        result = ping(lab, a, c)
    finally:
        addressed_to_b = snoop.close()
    rtts = sorted(result.rtt_ms.values())
    p50 = rtts[len(rtts) // 2]
    delivery = (1 - 0.10) * (1 - 0.20)
    lo, hi = m.binomial_acceptance(result.sent, delivery)
    print(f"\nrelay: rtt p50 {p50:.2f} ms (want 20±{tolerance_ms(20):.1f}); "
          f"{result.received}/{result.sent} back (99 % interval {lo}..{hi}); "
          f"frames for n1 seen at n2: {addressed_to_b}")
    assert abs(p50 - 20.0) <= tolerance_ms(20.0)  # 4 + 8 + 6 + 2
    assert rtts[len(rtts) // 20] >= 20.0 - tolerance_ms(20.0)
    assert lo <= result.received <= hi
    assert addressed_to_b == 0  # A's frames go to its next hop, B, and to nobody else


def mac_of(lab: NetnsLab, node: LabNode) -> bytes:
    shown = ip(lab, "cat", f"/sys/class/net/{node.ifname}/address", node=node)
    return bytes.fromhex(shown.strip().replace(":", ""))


class Snoop:
    """A promiscuous packet socket on one node: counts the frames that reach it addressed to
    another's MAC."""

    def __init__(self, node: LabNode, mac: bytes) -> None:
        with entered_netns(node.netns_path):
            self.sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(0x0003))
            index = socket.if_nametoindex(node.ifname)
        self.sock.bind((node.ifname, 0))
        packet_mr_promisc, packet_add_membership, sol_packet = 1, 1, 263
        self.sock.setsockopt(sol_packet, packet_add_membership,
                             struct.pack("iHH8s", index, packet_mr_promisc, 0, b""))
        self.sock.settimeout(0.05)
        self.mac, self.count = mac, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                frame, address = self.sock.recvfrom(64)
            except TimeoutError:
                continue
            if frame[:6] == self.mac and address[2] != socket.PACKET_OUTGOING:  # not its own
                self.count += 1

    def close(self) -> int:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()
        return self.count


def test_a_forwarding_robot_cannot_change_its_own_deltaq(
        lab: NetnsLab, medium: MediumShaper) -> None:
    a, b = lab.nodes[:2]
    medium.apply_matrix(matrix(lab, {("n0", "n1"): (0.20, 6.0), ("n1", "n0"): (0.0, 9.0)}))
    medium.flush()
    before = ping(lab, a, b)
    # b does everything CAP_NET_ADMIN lets it do in its own namespace
    ip(lab, "sh", "-c", f"nft flush ruleset; tc qdisc del dev {b.ifname} root 2>/dev/null; "
       f"iptables -F; ip link set {b.ifname} down; "
       f"ip link set {b.ifname} address 02:42:de:ad:be:ef; ip addr flush dev {b.ifname}; "
       f"ip route flush table main; ip addr add {b.ip}/{lab.prefixlen} dev {b.ifname}; "
       f"ip link set {b.ifname} up", node=b)
    # a's ARP entry for b's old MAC would go stale as a real one does; here at once
    ip(lab, "ip", "neigh", "flush", "dev", a.ifname, node=a)
    after = ping(lab, a, b)
    for label, result in (("before", before), ("after", after)):
        rtts = sorted(result.rtt_ms.values())
        lo, hi = m.binomial_acceptance(result.sent, 0.80)
        p50 = rtts[len(rtts) // 2]
        print(f"\n{label}: rtt p50 {p50:.2f} ms, {result.received}/{result.sent} (99 % {lo}..{hi})")
        assert abs(p50 - 15.0) <= tolerance_ms(15.0), label
        assert lo <= result.received <= hi, label


def test_close_removes_the_bridges_tables_and_rune_down_the_orphans(lab: NetnsLab) -> None:
    bridge_ns = LocalNetns(f"/run/netns/{lab.bridge_netns}")
    made = MediumShaper(bridge_ns)
    for me in lab.nodes[:2]:
        made.attach(me.name, me.ns, me.ifname, {})
    assert {(f, n) for f, n, _ in medium_tables(bridge_ns)} == {
        ("bridge", "rune_medium_br0"), ("inet", "rune_medium_br0")}
    assert remove_orphan_tables(bridge_ns) == []  # its bridge is there: a run's, kept
    made.close()
    assert medium_tables(bridge_ns) == []
    # a master that crashed: its tables stay until the bridge has gone, then rune down takes them
    crashed = MediumShaper(bridge_ns)
    crashed.attach("n0", lab.nodes[0].ns, lab.nodes[0].ifname, {})
    crashed.scheduler.close()  # the master's process ends, its tables stay
    ip(lab, "ip", "link", "del", "br0")
    assert sorted(remove_orphan_tables(bridge_ns)) == ["bridge rune_medium_br0",
                                                       "inet rune_medium_br0"]
    assert medium_tables(bridge_ns) == []


def test_a_detached_robot_hears_nothing_and_the_rest_go_on(lab: NetnsLab,
                                                          medium: MediumShaper) -> None:
    pairs = {("n0", r): (0.0, 2.0) for r in ("n1", "n2")}
    medium.apply_matrix(matrix(lab, pairs))
    medium.detach("n1")  # a robot out of the run (failed, killed)
    medium.apply_matrix(matrix(lab, pairs))  # the step after: its pairs stay cut
    medium.flush()
    receivers = {n.name: Receiver(n, socket.AF_INET) for n in lab.nodes[1:3]}
    try:
        send_from(lab.nodes[0], "subnet-broadcast", lab)
        time.sleep(0.2)
    finally:
        got = {name: r.close() for name, r in receivers.items()}
    assert got == {"n1": 0, "n2": COUNT}
    assert medium.attached() == ["n0", "n2", "n3", "n4", "n5"]
