"""Real-container tier: unprivileged robot containers, shaped from outside via their netns.

The robot containers run with every capability dropped; the shaper (root, on the host, as the
master is) enters each one's netns through ``/proc/<pid>/ns/net`` (pid from ``docker
inspect``). The traffic is the containers' own: a UDP echo in one robot, a UDP prober in the
other, both unprivileged Python processes.

Reproduce: ``.venv/bin/pytest -s -m docker tests/integration/test_shaper_docker.py``.
"""

from __future__ import annotations

import json
import subprocess
import textwrap
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
from container_probes import ECHO, PROBE, PYTHON
from measure import binomial_acceptance

from channel.deltaq import DeltaQ
from channel.netns import LocalNetns
from channel.shaper import BACKENDS, probe_backend

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.usefixtures("root_user")]

NETLINK_ATTEMPT = textwrap.dedent("""
    import socket
    from channel.shaper import netlink as nl
    sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, 0)
    sock.bind((0, 0))
    rtnl = nl.RtnlSocket(sock)  # a plain socket: no SO_*BUFFORCE, which would need privilege
    try:
        rtnl.transact([nl.Request(nl.root_qdisc_delete(socket.if_nametoindex("eth0")), "x")])
        print("ALLOWED")
    except OSError as err:
        print("REFUSED", err.errno)
""")


@dataclass
class Robot:
    name: str
    container: object
    pid: int
    ip: str
    ifname: str = "eth0"


@pytest.fixture
def robots(docker_client, robot_image: str) -> Iterator[list[Robot]]:
    tag = f"shp{uuid.uuid4().hex[:6]}"
    labels = {"rune.test": "shaper", "rune.test.run": tag}
    network = docker_client.networks.create(tag, driver="bridge", internal=True, labels=labels)
    made = []
    try:
        for i in range(2):
            made.append(docker_client.containers.run(
                robot_image, entrypoint=[PYTHON, "-c", ECHO], name=f"{tag}-r{i}", detach=True,
                cap_drop=["ALL"], network=network.name, labels=labels,
            ))  # fmt: skip
        out = []
        for i, container in enumerate(made):
            container.reload()
            deadline = time.monotonic() + 20
            while container.attrs["State"]["Pid"] == 0 and time.monotonic() < deadline:
                time.sleep(0.2)
                container.reload()
            ip = container.attrs["NetworkSettings"]["Networks"][network.name]["IPAddress"]
            out.append(Robot(f"r{i}", container, container.attrs["State"]["Pid"], ip))
        yield out
    finally:
        for container in made:
            container.remove(force=True)
        network.remove()


def netns_state(pid: int) -> str:
    cmd = ["nsenter", f"--net=/proc/{pid}/ns/net", "sh", "-c", "tc qdisc show; nft list ruleset"]
    return subprocess.run(cmd, capture_output=True, text=True, check=True).stdout


def test_unprivileged_robots_are_shaped_from_outside(robots: list[Robot]) -> None:
    a, b = robots
    before = netns_state(a.pid)
    shaper = BACKENDS.create(probe_backend())
    try:
        shaper.attach(a.name, LocalNetns.of_pid(a.pid), a.ifname, {b.name: b.ip})
        shaper.attach(b.name, LocalNetns.of_pid(b.pid), b.ifname, {a.name: a.ip})
        shaper.apply(a.name, {b.name: DeltaQ(0.10, 20.0, 0.0, 2e6)})
        shaper.apply(b.name, {a.name: DeltaQ(0.0, 20.0, 0.0, 2e6)})
        shaper.flush()
        tamper = a.container.exec_run([PYTHON, "-c", NETLINK_ATTEMPT])
        probe = a.container.exec_run([PYTHON, "-c", PROBE, b.ip, "1000", "0.004"])
    finally:
        shaper.close()
    result = json.loads(probe.output.decode().strip().splitlines()[-1])
    lost = result["sent"] - result["received"]
    lo, hi = binomial_acceptance(result["sent"], 0.10)
    print(f"\ncontainer→container UDP RTT p50 {result['p50']:.2f} ms (want 40±5), "
          f"lost {lost}/{result['sent']} (99% interval {lo}..{hi}); robot's own netlink: "
          f"{tamper.output.decode().strip()}")  # fmt: skip
    assert tamper.output.decode().split()[0] == "REFUSED"  # the robot cannot undo its shaping
    assert abs(result["p50"] - 40.0) <= 5.0
    assert lo <= lost <= hi
    assert netns_state(a.pid) == before
