"""Multi-host on one machine, for real: ``tests/multihost/cluster.sh`` makes a swarm of three
extra Docker engines (each in its own network namespace, with its own hostname), copies the
testbed's images into each, carries UDP between containers on different nodes over an overlay
network, and ``down`` leaves nothing: no process, mount, netns, link, iptables rule or file.

The host's own engine is only read from (``docker save``) and must still be running at the end.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import statistics
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import docker
import docker.errors
import pytest
from clusterctl import RUN_DIR, cluster
from polling import wait_for

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow, pytest.mark.multihost]

STATE_DIR = Path("/var/lib/rune-cluster")
HOST_PIDFILE = Path("/var/run/docker.pid")
NODES = 3
NAMES = [f"node{k}" for k in range(1, NODES + 1)]
SUBNET = "10.211.0.0/24"  # the test overlay's own subnet; the nodes' link is 10.199.0.0/24
PYTHON = "/opt/rune/bin/python"  # the robot image's interpreter
PINGS = 500

ECHO_SERVER = """
import socket
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("0.0.0.0", 9999))
while True:
    data, peer = s.recvfrom(2048)
    s.sendto(peer[0].encode() + b"|" + data, peer)
"""

# Waits for the server (its container may still be starting on the other node), then measures
# PINGS round trips of 64-byte datagrams, one at a time; prints one JSON line.
ECHO_CLIENT = """
import json, socket, sys, time
server, pings = sys.argv[1], int(sys.argv[2])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.settimeout(0.5)
deadline = time.monotonic() + 60
while True:
    s.sendto(b"hello", (server, 9999))
    try:
        reply, _ = s.recvfrom(2048)
        break
    except TimeoutError:
        if time.monotonic() > deadline:
            print(json.dumps({"error": "no reply from " + server + " in 60 s"}))
            sys.exit(1)
peer = reply.split(b"|", 1)[0].decode()
rtts, payload = [], b"x" * 64
s.settimeout(1.0)
for i in range(pings):
    t = time.perf_counter()
    s.sendto(payload + str(i).encode(), (server, 9999))
    try:
        while True:  # skip a late answer to an earlier ping
            reply, _ = s.recvfrom(2048)
            if reply.endswith(payload + str(i).encode()):
                break
        rtts.append((time.perf_counter() - t) * 1000)
    except TimeoutError:
        pass
print(json.dumps({"peer": peer, "sent": pings, "rtts_ms": rtts}))
"""


def _processes_naming(*needles: str) -> dict[int, str]:
    """Live processes (not zombies) whose command line contains one of ``needles``."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if state != "Z" and any(n in cmdline for n in needles):
            found[int(entry.name)] = cmdline
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _traces() -> list[str]:
    """Whatever of a cluster is on this machine (empty when there is none)."""
    left = []
    netns = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    left += [f"netns {line.split()[0]}" for line in netns.splitlines()
             if line.startswith("rune-node")]
    links = subprocess.run(["ip", "-o", "link", "show"], capture_output=True, text=True).stdout
    for line in links.splitlines():
        name = line.split(": ")[1].split("@")[0]
        if name == "runecl0" or name.startswith("rcl-node"):
            left.append(f"link {name}")
    left += [f"mount {line.split()[4]}"
             for line in Path("/proc/self/mountinfo").read_text().splitlines()
             if "rune-cluster" in line or "rune-node" in line]
    rules = subprocess.run(["iptables", "-S", "FORWARD"], capture_output=True, text=True).stdout
    left += [f"iptables {r}" for r in rules.splitlines() if "runecl0" in r or "rune-cluster" in r]
    left += [f"process {pid}: {cmd[:100]}"
             for pid, cmd in _processes_naming(str(RUN_DIR), str(STATE_DIR)).items()]
    left += [f"path {p}" for p in (RUN_DIR, STATE_DIR) if p.exists()]
    return left


def _host_ids(refs: list[str]) -> dict[str, str]:
    """The image id each reference names in the host engine now (the CLI: not $DOCKER_HOST)."""
    out = subprocess.run(["docker", "-H", "unix:///var/run/docker.sock", "image", "inspect",
                          "--format", "{{.Id}}", *refs], capture_output=True, text=True,
                         check=True).stdout.split()
    return dict(zip(refs, out, strict=True))


def _fail_or_skip(reason: str) -> None:
    if os.environ.get("RUNE_ALLOW_SKIP") == "1":
        pytest.skip(reason)
    pytest.fail(f"{reason} (set RUNE_ALLOW_SKIP=1 to skip instead)")


@pytest.fixture(scope="module")
def images(docker_client, image_tag, robot_image) -> list[str]:
    """The testbed's three images, which must be in the host engine (``make images``)."""
    refs = [f"{name}:{image_tag}" for name in ("robot", "mapmanager", "rune-master")]
    for ref in refs:
        try:
            docker_client.images.get(ref)
        except docker.errors.ImageNotFound:
            _fail_or_skip(f"image {ref} is missing: run `make images`")
    return refs


@pytest.fixture(scope="module")
def swarm(images) -> Iterator[dict]:
    """``up 3`` with the testbed's images; ``down`` at the end, whatever happened."""
    if os.geteuid() != 0:
        _fail_or_skip("needs root")
    running = _processes_naming(f"--config-file {STATE_DIR}/")
    if running:
        pytest.fail(f"a cluster is already running (pids {sorted(running)}): this test would "
                    "remove it; run `bash tests/multihost/cluster.sh down` first")
    if _traces():  # what a killed earlier run left: nothing of it is running
        assert cluster("down").returncode == 0, "could not remove an earlier run's leftovers"
    host_pid = int(HOST_PIDFILE.read_text())
    before = _host_ids(images)
    t0 = time.monotonic()
    up = cluster("up", str(NODES), *images)
    up_s = time.monotonic() - t0
    # The host's images may be rebuilt meanwhile (`make images` of someone else's change): a node
    # holds the image the tag named at some moment of the copy, before or after.
    after = _host_ids(images)
    copied = {ref: {before[ref], after[ref]} for ref in images}
    try:
        assert up.returncode == 0, f"cluster.sh up failed:\n{up.stderr}"
        print(f"\nup {NODES} with {len(images)} images: {up_s:.1f} s\n{up.stderr}")
        pids = {k: int((RUN_DIR / f"node{k}.pid").read_text()) for k in range(1, NODES + 1)}
        yield {"up_s": up_s, "pids": pids, "host_pid": host_pid, "images": images,
               "copied": copied}
    finally:
        cluster("down")


@pytest.fixture(scope="module")
def nodes(swarm) -> Iterator[dict[int, docker.DockerClient]]:
    """A Docker SDK client per node, on its own socket."""
    clients = {k: docker.DockerClient(base_url=f"unix://{RUN_DIR}/node{k}.sock", timeout=120)
               for k in range(1, NODES + 1)}
    yield clients
    for c in clients.values():
        c.close()


def test_three_ready_nodes_with_their_own_hostnames_and_netns(nodes, swarm):
    listed = {n.attrs["Description"]["Hostname"]: n.attrs for n in nodes[1].nodes.list()}
    assert sorted(listed) == NAMES
    assert all(a["Status"]["State"] == "ready" for a in listed.values()), listed
    assert listed["node1"]["ManagerStatus"]["Leader"] is True
    assert [listed[n]["Spec"]["Role"] for n in NAMES] == ["manager", "worker", "worker"]
    for k, client in nodes.items():
        info = client.info()
        assert info["Name"] == f"node{k}"
        assert info["Swarm"]["LocalNodeState"] == "active"
        assert info["Swarm"]["NodeAddr"] == f"10.199.0.{10 + k}"
        assert info["DockerRootDir"] == f"{STATE_DIR}/node{k}"
        # the engine runs in its own netns, not in the host's
        engine_ns = os.stat(f"/proc/{swarm['pids'][k]}/ns/net").st_ino
        assert engine_ns == os.stat(f"/run/netns/rune-node{k}").st_ino
        assert engine_ns != os.stat("/proc/self/ns/net").st_ino
    assert _alive(swarm["host_pid"]), "the host's own engine is not running"


def test_status_and_env(swarm):
    status = cluster("status")
    assert status.returncode == 0, status.stderr
    lines = status.stdout.splitlines()
    assert [line.split()[0] for line in lines] == NAMES
    assert lines[0].split()[1:] == [f"unix://{RUN_DIR}/node1.sock", "10.199.0.11", "active",
                                    "manager"]
    env = cluster("env")
    assert env.returncode == 0, env.stderr
    assert env.stdout.splitlines() == [
        f"export DOCKER_HOST=unix://{RUN_DIR}/node1.sock",
        f"export RUNE_NODE_SOCKET='{RUN_DIR}/{{{{.Node.Hostname}}}}.sock'"]


def test_every_image_on_every_node(nodes, swarm):
    for ref in swarm["images"]:
        for k, client in nodes.items():
            assert client.images.get(ref).id in swarm["copied"][ref], f"{ref} on node{k}"


def _missing(nodes: dict[int, docker.DockerClient], want: dict[str, str]) -> list[str]:
    """The log lines cluster.sh prints for what ``up`` must copy: per node, what differs."""
    lines = []
    for k, client in nodes.items():
        refs = []
        for ref, image_id in want.items():
            try:
                if client.images.get(ref).id == image_id:
                    continue
            except docker.errors.ImageNotFound:
                pass
            refs.append(ref)
        if refs:
            lines.append(f"cluster.sh: node{k}: loading {' '.join(refs)}")
    return sorted(lines)


def _up_loads_what_differs(nodes: dict[int, docker.DockerClient], images: list[str]
                           ) -> tuple[list[str], float]:
    """``up`` again: it must copy exactly what differs from the host (the loads it printed)."""
    before = _host_ids(images)
    expected = _missing(nodes, before)
    t0 = time.monotonic()
    again = cluster("up", str(NODES), *images)
    took = time.monotonic() - t0
    assert again.returncode == 0, again.stderr
    loads = sorted(line for line in again.stderr.splitlines() if "loading" in line)
    if _host_ids(images) == before:  # else the host rebuilt an image meanwhile: loads may differ
        assert loads == expected, again.stderr
        assert _missing(nodes, before) == []
    return loads, took


def test_up_again_loads_only_what_is_missing(nodes, swarm):
    images = swarm["images"]
    ref = images[1]  # mapmanager: only its own top layers go, the others share the rest
    nodes[3].images.remove(ref)
    loads, took = _up_loads_what_differs(nodes, images)
    assert any(line.startswith("cluster.sh: node3: loading") and ref in line.split()
               for line in loads), loads
    print(f"\nup {NODES} again, {ref} missing on node3: {took:.1f} s")
    loads, took = _up_loads_what_differs(nodes, images)
    print(f"up {NODES} again, nothing missing: {took:.1f} s {loads}")
    refused = cluster("up", str(NODES - 1))
    assert refused.returncode == 1
    assert "run 'cluster.sh down' first" in refused.stderr


def _rx_packets(k: int) -> int:
    """Packets the host's end of node K's veth received: what node K sent onto the bridge."""
    return int(Path(f"/sys/class/net/rcl-node{k}/statistics/rx_packets").read_text())


def _start(client: docker.DockerClient, image: str, name: str, net: str, ip: str,
           args: list[str]) -> str:
    """A container on ``client``'s node, on overlay ``net`` at ``ip``; returns its id."""
    api = client.api
    cid = api.create_container(
        image, entrypoint=[PYTHON], command=args, name=name,
        host_config=api.create_host_config(network_mode=net),
        networking_config=api.create_networking_config(
            {net: api.create_endpoint_config(ipv4_address=ip)}))["Id"]
    api.start(cid)
    return cid


def test_overlay_carries_udp_between_nodes(nodes, swarm):
    image = swarm["images"][0]  # robot:<version>
    tag = uuid.uuid4().hex[:6]
    net = f"rcl-test-{tag}"
    server_ip, client_ip = "10.211.0.12", "10.211.0.13"
    ipam = docker.types.IPAMConfig(pool_configs=[docker.types.IPAMPool(subnet=SUBNET)])
    network = nodes[1].networks.create(net, driver="overlay", attachable=True, internal=True,
                                       ipam=ipam)
    made: list[tuple[docker.DockerClient, str]] = []
    try:
        assert network.attrs["Internal"] is True
        # the manager fills an overlay's IPAM in once it has allocated it, after the create
        config = wait_for(lambda: network.reload() or network.attrs["IPAM"]["Config"], 30,
                          lambda: f"the overlay's IPAM config: {network.attrs['IPAM']}")
        assert config[0]["Subnet"] == SUBNET
        sent_by = {k: _rx_packets(k) for k in (2, 3)}
        server = _start(nodes[2], image, f"echo-server-{tag}", net, server_ip,
                        ["-c", ECHO_SERVER])
        made.append((nodes[2], server))
        client = _start(nodes[3], image, f"echo-client-{tag}", net, client_ip,
                        ["-c", ECHO_CLIENT, server_ip, str(PINGS)])
        made.append((nodes[3], client))
        # each container is on its own node's engine, which is in its own netns
        assert nodes[2].containers.get(server).attrs["State"]["Running"]
        with pytest.raises(docker.errors.NotFound):
            nodes[3].containers.get(server)
        exit_code = nodes[3].api.wait(client, timeout=180)["StatusCode"]
        out = nodes[3].api.logs(client, stdout=True, stderr=True).decode()
        assert exit_code == 0, out
        result = json.loads(out.strip().splitlines()[-1])
        assert result["peer"] == client_ip  # the server saw the client's own overlay address
        rtts = result["rtts_ms"]
        assert len(rtts) >= PINGS * 0.99, f"{PINGS - len(rtts)} of {PINGS} lost"
        # the datagrams (VXLAN-encapsulated) crossed the host's bridge, both ways
        for k in (2, 3):
            assert _rx_packets(k) - sent_by[k] >= len(rtts), f"node{k}'s veth"
        q = statistics.quantiles(rtts, n=100)
        median = statistics.median(rtts)
        print(f"\nUDP echo node3 -> node2 over the overlay, {len(rtts)}/{PINGS} answered: "
              f"min {min(rtts):.3f} ms, median {median:.3f} ms, p99 {q[98]:.3f} ms, "
              f"max {max(rtts):.3f} ms")
        assert median < 20, f"median RTT {median:.2f} ms"
    finally:
        for node, cid in made:
            node.api.remove_container(cid, force=True)
        network.remove()


def _shim_socket(k: int, cid: str) -> Path:
    """Where containerd 1.6 puts the shim socket of container ``cid`` of node ``k``."""
    key = f"{RUN_DIR}/node{k}/containerd/containerd.sock/moby/{cid}"
    return Path("/run/containerd/s") / hashlib.sha256(key.encode()).hexdigest()


def test_down_leaves_nothing_even_after_a_crash(nodes, swarm, docker_client):
    # First a crash: node2's dockerd killed outright, its container, shim and mounts left over.
    api = nodes[2].api
    cid = api.create_container(swarm["images"][0], entrypoint=["sleep"], command=["600"])["Id"]
    api.start(cid)
    container_pid = api.inspect_container(cid)["State"]["Pid"]
    shim = _shim_socket(2, cid)
    assert shim.exists(), f"no shim socket {shim}: the naming rule changed"
    os.kill(swarm["pids"][2], signal.SIGKILL)
    deadline = time.monotonic() + 10
    while _alive(swarm["pids"][2]) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _alive(container_pid), "the container should outlive its engine's crash"

    t0 = time.monotonic()
    down = cluster("down", timeout=300)
    took = time.monotonic() - t0
    assert down.returncode == 0, f"cluster.sh down failed:\n{down.stderr}"
    print(f"\ndown (node2 crashed): {took:.1f} s\n{down.stderr}")
    again = cluster("down")
    assert again.returncode == 0, f"a second down failed:\n{again.stderr}"

    assert _traces() == []
    for k, pid in swarm["pids"].items():
        assert not _alive(pid), f"node{k}'s dockerd {pid} is alive"
    assert not _alive(container_pid), "node2's container outlived down"
    assert not shim.exists()
    assert int(HOST_PIDFILE.read_text()) == swarm["host_pid"]
    assert _alive(swarm["host_pid"]), "the host's own engine stopped"
    assert docker_client.ping()
    status = cluster("status")
    assert status.returncode == 1
    assert cluster("env").returncode == 1
