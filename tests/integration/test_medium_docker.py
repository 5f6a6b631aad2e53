"""Real-container tier: a forwarding robot (``CAP_NET_ADMIN`` in its own namespace, as
``network.forwarding`` starts it) undoes everything it can reach, and changes nothing.

The medium shapes on the experiment network's bridge on the host, and the robot's CONDUITs on
the management network are kept on that network's bridge too (``conduits.bridge_guard``):
both out of the container's namespace. Measured on packets: the containers' own UDP echo and
prober, before and after the robot flushed its nft tables, qdiscs and routes and took a new
MAC; and which of two spaces it can still reach over the management network.

Reproduce: ``.venv/bin/pytest -s tests/integration/test_medium_docker.py``.
"""

from __future__ import annotations

import json
import subprocess
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
from container_probes import ECHO, PROBE, PYTHON
from measure import binomial_acceptance

from channel.deltaq import DeltaQMatrix
from channel.netns import LocalNetns
from channel.shaper.medium import MediumShaper
from rune_master.site.node import NodeWork, SpaceOnNode

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.usefixtures("root_user")]

#: What a robot holding CAP_NET_ADMIN can do to its own namespace.
UNDO_EVERYTHING = ("nft flush ruleset; tc qdisc del dev {ifname} root 2>/dev/null; "
                   "ip link set {ifname} down; ip link set {ifname} address 02:42:de:ad:be:ef; "
                   "ip link set {ifname} up; ip route flush table main; "
                   "ip route add {subnet} dev {ifname}; echo done")


@dataclass
class Box:
    container: object
    pid: int
    ip: str

    @property
    def netns(self) -> LocalNetns:
        return LocalNetns.of_pid(self.pid)


def started(client, image: str, tag: str, name: str, network, labels: dict,
            forwarding: bool = False) -> Box:
    extra = {"cap_add": ["NET_ADMIN"]} if forwarding else {}
    container = client.containers.run(
        image, entrypoint=[PYTHON, "-c", ECHO], name=f"{tag}-{name}", detach=True,
        cap_drop=["ALL"], security_opt=["no-new-privileges"], network=network.name,
        labels=labels, **extra)
    deadline = time.monotonic() + 20
    container.reload()
    while container.attrs["State"]["Pid"] == 0 and time.monotonic() < deadline:
        time.sleep(0.2)
        container.reload()
    ip = container.attrs["NetworkSettings"]["Networks"][network.name]["IPAddress"]
    return Box(container, container.attrs["State"]["Pid"], ip)


@pytest.fixture
def lab(docker_client, robot_image: str) -> Iterator[tuple[dict[str, Box], object]]:
    tag = f"fwd{uuid.uuid4().hex[:6]}"
    labels = {"rune.test": "medium", "rune.test.run": tag}
    network = docker_client.networks.create(tag, driver="bridge", internal=True, labels=labels)
    boxes: dict[str, Box] = {}
    try:
        for name in ("station", "router", "other"):
            boxes[name] = started(docker_client, robot_image, tag, name, network, labels,
                                  forwarding=name == "router")
        yield boxes, network
    finally:
        for box in boxes.values():
            box.container.remove(force=True)
        network.remove()


def probe(box: Box, dst: str, count: int = 400) -> dict:
    run = box.container.exec_run([PYTHON, "-c", PROBE, dst, str(count), "0.005"])
    assert run.exit_code == 0, run.output
    return json.loads(run.output.decode().strip().splitlines()[-1])


def undo_everything(box: Box, subnet: str) -> None:
    run = box.container.exec_run(["sh", "-c", UNDO_EVERYTHING.format(ifname="eth0",
                                                                     subnet=subnet)])
    assert run.exit_code == 0 and b"done" in run.output, run.output


def test_a_forwarding_robot_that_undoes_its_namespace_keeps_its_deltaq(lab) -> None:
    boxes, network = lab
    station, router = boxes["station"], boxes["router"]
    medium = MediumShaper()
    try:
        for name in ("station", "router"):
            medium.attach(name, boxes[name].netns, "eth0", {})
        names = ("station", "router")
        loss = np.array([[1.0, 0.2], [0.0, 1.0]])
        delay = np.array([[0.0, 6.0], [9.0, 0.0]])
        medium.apply_matrix(DeltaQMatrix(names, loss, delay, np.zeros((2, 2)),
                                         np.full((2, 2), 20e6), np.ones((2, 2), dtype=bool)))
        medium.flush()
        before = probe(station, router.ip)
        network.reload()
        subnet = network.attrs["IPAM"]["Config"][0]["Subnet"]
        undo_everything(router, subnet)
        # the station's ARP entry for the old MAC would go stale as any does; here at once
        subprocess.run(["nsenter", f"--net=/proc/{station.pid}/ns/net", "ip", "neigh", "flush",
                        "all"], check=True)
        after = probe(station, router.ip)
    finally:
        medium.close()
    lo, hi = binomial_acceptance(400, 0.8)
    for label, result in (("before", before), ("after", after)):
        print(f"\n{label}: {result} (want rtt 15±2.5 ms, received {lo}..{hi})")
        assert lo <= result["received"] <= hi, label
        assert abs(result["p50"] - 15.0) <= 2.5, label


def echoed(sender: Box, ip: str) -> int:
    """How many of 20 datagrams ``sender`` sent to ``ip``'s echo came back (a send its own
    CONDUIT table drops fails with EPERM: none came back)."""
    source = ("import socket\ns = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
              "s.settimeout(1.0)\ngot = 0\n"
              f"for i in range(20):\n    try:\n        s.sendto(b'x', ('{ip}', 9000))\n"
              "        s.recv(64); got += 1\n    except OSError:\n        pass\n"
              "print(got)\n")
    run = sender.container.exec_run([PYTHON, "-c", source])
    assert run.exit_code == 0, run.output
    return int(run.output.decode().strip().splitlines()[-1])


def test_a_forwarding_robots_conduits_hold_on_the_bridge(lab) -> None:
    boxes, network = lab
    router, station, other = boxes["router"], boxes["station"], boxes["other"]
    network.reload()
    subnet = network.attrs["IPAM"]["Config"][0]["Subnet"]
    work = NodeWork(MediumShaper(), barrier_ip="192.0.2.1")  # no shaper attached: management
    space = SpaceOnNode("router", router.netns, router.ip, None, may_send_to=(station.ip,),
                        forwarding=True)
    try:
        work.prepare([space])
        assert echoed(router, station.ip) == 20 and echoed(router, other.ip) == 0
        undo_everything(router, subnet)  # its own CONDUIT table goes
        reached = {"station": echoed(router, station.ip), "other": echoed(router, other.ip)}
    finally:
        assert work.close() == []
    print(f"\nafter the flush, echoes from: {reached}")
    assert reached == {"station": 20, "other": 0}
    assert echoed(router, other.ip) == 20  # the guard was what held it: gone with the run


#: Counts the datagrams to port 9100 for ``seconds`` (a multicast group joined when given)
#: and writes the count to /tmp/heard.
HEAR = ("import socket, struct, sys, time\n"
        "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
        "s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)\n"
        "s.bind(('', 9100))\n"
        "if sys.argv[1] != '-':\n"
        "    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,\n"
        "                 struct.pack('4s4s', socket.inet_aton(sys.argv[1]),\n"
        "                             socket.inet_aton('0.0.0.0')))\n"
        "s.settimeout(0.2)\nend, n = time.monotonic() + float(sys.argv[2]), 0\n"
        "while time.monotonic() < end:\n"
        "    try:\n        s.recv(64); n += 1\n    except OSError:\n        pass\n"
        "open('/tmp/heard', 'w').write(str(n))\n")
SAY = ("import socket, sys, time\n"
       "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
       "s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)\n"
       "s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)\n"
       "for i in range(int(sys.argv[2])):\n"
       "    s.sendto(b'hello', (sys.argv[1], 9100)); time.sleep(0.003)\n")


@pytest.mark.parametrize(("dst", "group"), [("239.7.7.7", "239.7.7.7"),
                                            ("255.255.255.255", "-")])
def test_ipv4_multicast_and_limited_broadcast_cross_a_docker_network_per_receiver(
        lab, dst: str, group: str) -> None:
    """On a real (internal) Docker network: Docker's isolation drops a bridged frame addressed
    outside the subnet, unless the medium excepts its bridge (``isolation_exception``); then
    each receiver hears a multicast or limited broadcast with its own pair's loss."""
    boxes, _ = lab
    medium = MediumShaper()
    names = ("station", "router", "other")
    sent = 600
    try:
        for name in names:
            medium.attach(name, boxes[name].netns, "eth0", {})
        loss = np.array([[1.0, 0.3, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        medium.apply_matrix(DeltaQMatrix(names, loss, np.full((3, 3), 2.0), np.zeros((3, 3)),
                                         np.full((3, 3), 20e6), np.ones((3, 3), dtype=bool)))
        medium.flush()
        for name in ("router", "other"):
            boxes[name].container.exec_run([PYTHON, "-c", HEAR, group, "6"], detach=True)
        time.sleep(1.0)
        said = boxes["station"].container.exec_run([PYTHON, "-c", SAY, dst, str(sent)])
        assert said.exit_code == 0, said.output
        time.sleep(6.0)
        heard = {name: int(boxes[name].container.exec_run(["cat", "/tmp/heard"]).output)
                 for name in ("router", "other")}
    finally:
        medium.close()
    lo, hi = binomial_acceptance(sent, 0.7)
    print(f"\n{dst}: router heard {heard['router']}/{sent} (loss 0.3: {lo}..{hi}), other "
          f"{heard['other']}/{sent} (loss 0)")
    assert lo <= heard["router"] <= hi
    assert heard["other"] >= sent - 2  # loss 0: all of them (a frame or two at the start)


def test_the_isolation_exception_goes_with_the_medium_and_rune_down_takes_an_orphan(lab):
    from channel.shaper.medium import (
        DOCKER_USER,
        isolation_exception,
        remove_orphan_exceptions,
        remove_orphan_tables,
    )

    boxes, _ = lab
    host = LocalNetns.own()

    def there(bridge: str) -> bool:
        return host.run(["iptables", "-w", "5", "-C", DOCKER_USER,
                         *isolation_exception(bridge)], None, False).returncode == 0

    medium = MediumShaper()
    medium.attach("station", boxes["station"].netns, "eth0", {})
    bridge = medium.bridge
    assert bridge and there(bridge)
    assert remove_orphan_exceptions(host) == []  # its bridge is there: a run's, kept
    medium.close()
    assert not there(bridge)
    crashed = MediumShaper()  # a master that crashed: its rule stays until rune down
    crashed.attach("station", boxes["station"].netns, "eth0", {})
    crashed.scheduler.close()
    assert there(bridge)
    assert f"iptables {DOCKER_USER} {bridge}" in remove_orphan_tables(host, every=True)
    assert not there(bridge)
