"""Experiments across a swarm of three engines, for real (``tests/multihost/cluster.sh``).

The master runs here, talking to the swarm's manager (node1) as ``DOCKER_HOST`` would make it;
each node's agent shapes and relays for the spaces on it. Checked, with real containers,
packets and nodes:

* scenario 3 with its spaces spread over every node (``any``): every robot arrives, nothing
  collides; a node that lacks the robot image gets it from the master; every robot captured,
  each node's agent tapping its own, in one file whose taps hold what the robots counted;
* what crosses the experiment network between robots on different nodes is their ΔQ (RTT, loss,
  rate, within the single-host shaper tests' tolerances), and a pair no CONDUIT joins passes
  nothing on either network;
* on the per-receiver medium, a broadcast and multicasts (IPv4, IPv6 link-local) from one node
  reach robots on all three, each with its own pair's loss and delay; unicast, and relays
  through forwarding robots on three nodes, cross hop by hop; a forwarding robot's flushed
  CONDUIT table changes nothing of what it reaches;
* a SPACE placed on a node that is not there is an error naming its position and the nodes, and
  nothing is started anywhere;
* a master killed with SIGKILL is cleaned up by ``rune down`` on every node;
* a node whose machine crashes mid-run: its spaces are failed, the run goes on and finishes
  with results that say which node and which spaces (last: it takes node3 down);
* and afterwards nothing labelled is left on any node.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import docker
import pytest
from clusterctl import MANAGER, NODE_SOCKET, cluster, node_client
from container_probes import (
    BLAST,
    ECHO,
    PORT,
    PROBE,
    PYTHON,
    REACH,
    RECEIVE_LABELLED,
    SEND_LABELLED,
    SINK,
)
from measure import binomial_acceptance
from rune_text import rune_definition

from channel.capture import pcapng
from channel.deltaq import DeltaQ
from rune_master.control.api_models import ExperimentCreate
from rune_master.control.inputs import InputFolders
from rune_master.control.testbed import Testbed
from rune_master.definitions import DefinitionError, FaultModel
from rune_master.site.containers import DockerRuntime
from rune_master.site.labels import selector
from rune_master.site.subnets import BLOCK_PREFIX
from runespace.logs import read_jsonl

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow, pytest.mark.multihost]

REPO = Path(__file__).resolve().parents[2]
NAMES = ("node1", "node2", "node3")


@pytest.fixture(scope="module")
def swarm(image_tag, robot_image) -> Iterator[dict[str, docker.DockerClient]]:
    """Three nodes with the testbed's images; ``down`` at the end, whatever happened."""
    if os.geteuid() != 0:
        pytest.fail("needs root (network namespaces, engines, a bridge)")
    images = [f"{n}:{image_tag}" for n in ("robot", "mapmanager", "rune-master")]
    up = cluster("up", "3", *images)
    assert up.returncode == 0, up.stderr
    os.environ["RUNE_NODE_SOCKET"] = NODE_SOCKET
    try:
        yield {n: node_client(n) for n in NAMES}
    finally:
        os.environ.pop("RUNE_NODE_SOCKET", None)
        down = cluster("down")
        assert down.returncode == 0, down.stderr


@pytest.fixture()
def testbed(swarm, image_tag, tmp_path) -> Testbed:
    return Testbed(DockerRuntime(docker.DockerClient(base_url=MANAGER)), image_tag,
                   tmp_path / "results", tmp_path / "compose",
                   inputs=InputFolders.of([REPO / "scenarios", tmp_path]))


def nothing_labelled(nodes: dict[str, docker.DockerClient], wait_s: float = 90) -> list[str]:
    """Whatever of ours is still on any node that is up, once swarm has had ``wait_s`` to reap
    the tasks of the services teardown removed (each node removes its own, a little later)."""
    deadline = time.monotonic() + wait_s
    while True:
        left = _labelled(nodes)
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(1)


def _labelled(nodes: dict[str, docker.DockerClient]) -> list[str]:
    left = [f"service {s.name}" for s in nodes["node1"].services.list(filters=selector())]
    for name, client in nodes.items():
        try:
            left += [f"{name}: container {c.name}"
                     for c in client.containers.list(all=True, filters=selector(),
                                                     ignore_removed=True)]
            left += [f"{name}: network {n.name}" for n in client.networks.list(filters=selector())]
        except docker.errors.DockerException:  # a crashed node
            continue
    return left


def run_to_the_end(testbed: Testbed, body: ExperimentCreate, during=None):
    async def go():
        run = testbed.create(body)
        task = testbed.start(run.id)
        if during is not None:
            await during(run)
        await testbed.wait(run.id)
        assert task.done()
        return run

    return asyncio.run(go())


def folder_with(tmp_path: Path, scenario: Path, definition: str) -> Path:
    folder = tmp_path / "experiment"
    folder.mkdir(exist_ok=True)
    (folder / "scenario.yaml").write_text(scenario.read_text())
    (folder / "experiment.rune").write_text(definition)
    return folder


def anywhere(robots: int) -> str:
    return rune_definition({f"rb[01-{robots:02d}]": "any"})


def test_scenario3_across_three_nodes_every_robot_arrives(swarm, testbed, tmp_path,
                                                          image_tag):
    scenario = REPO / "scenarios/scenario3/scenario.yaml"
    robots = sum(1 for line in scenario.read_text().splitlines() if "{id: rb" in line)
    folder = folder_with(tmp_path, scenario, anywhere(robots))
    swarm["node3"].images.remove(f"robot:{image_tag}")  # node3 gets it from the master
    run = run_to_the_end(testbed, ExperimentCreate(
        scenario=str(folder / "scenario.yaml"), definition=str(folder / "experiment.rune"),
        mode="fast", capture=["rb*"]))
    meta = json.loads((run.folder / "run.json").read_text())
    summary = json.loads((run.folder / "summary.json").read_text())
    assert meta["state"] == "stopped", meta["why"]
    assert set(meta["placement"]) == set(NAMES)  # spaces on every node
    assert all(meta["placement"][n] for n in NAMES)
    assert summary["arrived"] == robots and summary["collisions"] == 0, summary
    # each node's agent captured its robots; the master merged them into one file, in which
    # a pair on two nodes is matched tap to tap as on one host
    capture = summary["capture"]
    packets = pcapng.read((run.folder / "capture.pcapng").read_bytes())
    assert len(packets) == capture["packets"] > 0
    node_of = {space: node for node, spaces in meta["placement"].items() for space in spaces}
    tapped = {p.interface.rpartition(":")[0] for p in packets}
    assert len({node_of[r] for r in tapped}) >= 2, "robots of several nodes in one file"
    across = [p for p in capture["pairs"] if node_of[p["sender"]] != node_of[p["receiver"]]]
    assert across, "some pair across nodes exchanged packets"
    for pair in capture["pairs"]:
        app = pair["application"]
        assert app["sent"] == app["robot_sent"], pair
        assert app["delivered"] == app["robot_received"], pair
    sent = [e for e in run.log.events if e["event"] == "image_sent"]
    assert {(e["node"], e["image"]) for e in sent} == {("node3", f"robot:{image_tag}")}
    assert swarm["node3"].images.get(f"robot:{image_tag}")
    assert (run.settings.compose_dir / run.id / "stack.yml").exists()
    # at once: the run is over only once no node holds a task container of it (the agent's)
    assert nothing_labelled(swarm, wait_s=0) == []


FIDELITY = """
name: fidelity
environment: {preset: indoor}
mode: realtime
time_limit_s: 600
robots:  # far from their goals: the run steps while we measure
  - {id: rb01, priority: 1, source: [0.0, 0.0], destination: [0.0, 280.0]}
  - {id: rb02, priority: 2, source: [6.0, 0.0], destination: [6.0, 280.0]}
  - {id: rb03, priority: 3, source: [3.0, 4.0], destination: [3.0, 284.0]}
"""
# rb01 (node2) and rb02 (node3) may talk; rb03 (node3) reaches only the Map Manager
PAIR_AND_STRANGER = rune_definition({"rb01": "node2", "rb[02-03]": "node3"},
                                    [("rb01", "rb02"), ("rb02", "rb01")], map_manager="node1")


async def probed_with(run, overrides: dict[tuple[str, str], DeltaQ], probe) -> dict:
    """Once the run steps: the pairs' ΔQ set as a user would (PUT /links), three steps to take
    hold, then ``probe(run)`` on a thread; the run stopped after; what the probe found."""
    while run.engine is None or run.engine.status.step < 4:
        assert not run.over, run.why
        await asyncio.sleep(0.2)
    for (src, dst), dq in overrides.items():
        run.deltaq.set_override(src, dst, dq)
    step = run.engine.status.step
    while run.engine.status.step < step + 3:
        await asyncio.sleep(0.1)
    try:
        return await asyncio.to_thread(probe, run)
    finally:
        run.stop("measured")


def stranger_heard(sender: tuple[docker.DockerClient, str],
                   receiver: tuple[docker.DockerClient, str], experiment_ip: str,
                   management_ip: str) -> list[str]:
    """The labels of what ``receiver`` (node, container; RECEIVE_LABELLED running in it) got of
    the datagrams ``sender`` sent to its addresses on both networks."""
    _exec(*sender, SEND_LABELLED, "experiment", experiment_ip, "management", management_ip,
          parse=False)
    time.sleep(1)
    got = receiver[0].containers.get(receiver[1]).exec_run(["cat", "/tmp/received"])
    return got.output.decode().split() if got.exit_code == 0 else []


def _exec(node: docker.DockerClient, container: str, source: str, *args: str,
          detach: bool = False, parse: bool = True):
    """Run a probe in a space's container on its node; its JSON line, when it prints one."""
    result = node.containers.get(container).exec_run([PYTHON, "-c", source, *args],
                                                     detach=detach)
    if detach:
        return None
    assert result.exit_code == 0, result.output
    return json.loads(result.output.decode().strip().splitlines()[-1]) if parse else None


def test_what_crosses_between_nodes_is_the_pairs_delta_q(swarm, testbed):
    async def measure(run) -> None:  # rb01 → rb02 lossy, back clean
        results.update(await probed_with(run, {
            ("rb01", "rb02"): DeltaQ(0.10, 20.0, 0.0, 2e6),
            ("rb02", "rb01"): DeltaQ(0.0, 20.0, 0.0, 2e6)}, probe))

    def probe(run) -> dict:
        c = {s: t.container_id for s, t in run.site.cluster.tasks.items()}
        ip = {s: a.experiment_ip for s, a in run.directory.items()}
        mgmt = {s: a.management_ip for s, a in run.directory.items()}
        n2, n3 = swarm["node2"], swarm["node3"]
        _exec(n3, c["rb02"], ECHO, detach=True)
        _exec(n2, c["rb01"], RECEIVE_LABELLED, detach=True)
        time.sleep(0.5)
        out = {"rtt": _exec(n2, c["rb01"], PROBE, ip["rb02"], "1000", "0.004")}
        # the clean direction, rb02 → rb01, offered twice its 2 Mbit/s
        with ThreadPoolExecutor(1) as pool:
            sink = pool.submit(_exec, n2, c["rb01"], SINK, str(PORT + 1), "3")
            time.sleep(0.5)
            _exec(n3, c["rb02"], BLAST, ip["rb01"], str(PORT + 1), "4e6", "3.5", "1200")
            out["rate"] = sink.result(30)
        out["stranger"] = stranger_heard((n3, c["rb03"]), (n2, c["rb01"]), ip["rb01"],
                                         mgmt["rb01"])
        return out

    results: dict = {}
    body = ExperimentCreate(scenario_text=FIDELITY, definition_text=PAIR_AND_STRANGER)
    run = run_to_the_end(testbed, body, measure)
    assert run.state == "stopped", run.why
    rtt = results["rtt"]
    lost = rtt["sent"] - rtt["received"]
    lo, hi = binomial_acceptance(rtt["sent"], 0.10)
    print(f"\nnode2 → node3 UDP RTT p50 {rtt['p50']:.2f} ms (want 40±5), lost {lost}/"
          f"{rtt['sent']} (99% interval {lo}..{hi}); stranger's datagrams: "
          f"{results['stranger']}")
    # HTB counts whole frames: 1200 bytes of payload are 1242 on the wire
    on_wire = results["rate"]["bps"] * 1242 / 1200
    print(f"rb02 → rb01 at twice 2 Mbit/s: {on_wire / 1e6:.2f} Mbit/s on the wire")
    assert abs(rtt["p50"] - 40.0) <= 5.0
    assert lo <= lost <= hi
    assert abs(on_wire - 2e6) <= 0.15 * 2e6
    assert results["stranger"] == [], "no CONDUIT, no traffic, on either network"
    assert nothing_labelled(swarm) == []


def test_faults_reach_the_spaces_on_their_nodes(swarm, testbed):
    """A pause thawed and a kill, each by its node's agent; a partition between robots on two
    nodes cuts what crosses, and heals."""
    async def inject(run) -> None:
        while run.engine is None or run.engine.status.step < 4:
            assert not run.over, run.why
            await asyncio.sleep(0.2)
        c = {s: t.container_id for s, t in run.site.cluster.tasks.items()}
        ip = {s: a.experiment_ip for s, a in run.directory.items()}
        _exec(swarm["node3"], c["rb02"], ECHO, detach=True)
        await asyncio.sleep(0.5)
        out["before"] = _exec(swarm["node2"], c["rb01"], REACH, "10", ip["rb02"])[ip["rb02"]]
        (cut,) = run.faults.post([FaultModel(for_s=8, partition=[["rb01"]])])
        (pause,) = run.faults.post([FaultModel(for_s=1.0, pause="rb03")])
        while run.faults.records[pause.id].outcome != "healed":
            await asyncio.sleep(0.1)
        out["during"] = _exec(swarm["node2"], c["rb01"], REACH, "10", ip["rb02"])[ip["rb02"]]
        while run.faults.records[cut.id].outcome != "healed":
            await asyncio.sleep(0.1)
        await asyncio.sleep(1.0)
        out["after"] = _exec(swarm["node2"], c["rb01"], REACH, "10", ip["rb02"])[ip["rb02"]]
        (kill,) = run.faults.post([FaultModel(kill="rb01")])
        while run.faults.records[kill.id].outcome != "applied":
            await asyncio.sleep(0.1)
        node2 = swarm["node2"].containers.get(c["rb01"])
        node2.reload()
        out["killed"] = node2.status
        step = run.engine.status.step
        while run.engine.status.step < step + 4:
            await asyncio.sleep(0.1)
        run.stop("faults checked")

    out: dict = {}
    body = ExperimentCreate(scenario_text=FIDELITY, definition_text=rune_definition(
        {"rb01": "node2", "rb[02-03]": "node3"}, map_manager="node1"))
    run = run_to_the_end(testbed, body, inject)
    assert run.state == "stopped", run.why
    assert out["before"] > 0 and out["during"] == 0 and out["after"] > 0, out
    assert out["killed"] == "exited", out
    assert run.barrier.failed["rb01"].startswith("killed by fault")
    journal = read_jsonl(run.folder / "faults.jsonl")
    assert [(e["kind"], e["outcome"]) for e in journal] == [
        ("partition", "applied"), ("pause", "applied"), ("pause", "healed"),
        ("partition", "healed"), ("kill", "applied")], journal
    assert nothing_labelled(swarm) == []


def test_a_space_on_a_node_that_is_not_there_starts_nothing(swarm, testbed):
    definition = PAIR_AND_STRANGER.replace("SPACE(rb01, node2,", "SPACE(rb01, node9,")
    with pytest.raises(DefinitionError) as e:
        testbed.create(ExperimentCreate(scenario_text=FIDELITY, definition_text=definition))
    (problem,) = e.value.problems
    line = definition.splitlines().index("SPACE(rb01, node9, robot.so.1)") + 1
    assert str(problem).startswith(f"<definition_text>:{line}:13: SPACE rb01: no node 'node9'")
    assert all(f"{n} (10.199.0.1{n[-1]}): ready" in str(problem) for n in NAMES)
    assert not testbed.runs and nothing_labelled(swarm) == []


def test_agents_that_reach_another_engine_fail_the_bring_up_naming_node_and_socket(
        swarm, testbed, monkeypatch):
    """Run without RUNE_NODE_SOCKET, the agents bind the default socket, which here is the
    host's own engine and not their node's: they must say so at bring-up, not shape other
    namespaces and lose every log at the end."""
    monkeypatch.setenv("RUNE_NODE_SOCKET", "/var/run/docker.sock")
    run = run_to_the_end(testbed, ExperimentCreate(scenario_text=FIDELITY,
                                                   definition_text=PAIR_AND_STRANGER,
                                                   mode="fast"))
    assert run.state == "failed", run.why
    assert run.why.startswith("bring-up: RuntimeError: node node"), run.why
    assert "the engine at /var/run/docker.sock has no container of rb0" in run.why, run.why
    assert "set RUNE_NODE_SOCKET" in run.why
    assert not any(e["event"] == "step" for e in run.log.events), "no step may run"
    assert nothing_labelled(swarm) == []


def test_rune_down_after_a_killed_master_leaves_nothing_on_any_node(swarm, tmp_path):
    port = 18471
    env = {**os.environ, "RUNE_TOKEN": "mh-crash", "DOCKER_HOST": MANAGER,
           "RUNE_NODE_SOCKET": NODE_SOCKET}
    rune = [sys.executable, "-m", "rune_master.cli"]
    master = subprocess.Popen([*rune, "serve", "--port", str(port), "--results",
                               str(tmp_path / "results"), "--compose-dir",
                               str(tmp_path / "compose")], env=env, cwd=REPO,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    import httpx

    try:
        client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60,
                              headers={"Authorization": "Bearer mh-crash"})
        deadline = time.monotonic() + 60
        while True:
            try:
                if client.get("/v1/experiments").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "rune serve did not answer"
            time.sleep(0.2)
        exp = client.post("/v1/experiments", json={"scenario_text": FIDELITY,
                                                   "definition_text": PAIR_AND_STRANGER})
        assert exp.status_code == 201, exp.text
        exp_id = exp.json()["id"]
        client.post(f"/v1/experiments/{exp_id}/start")
        deadline = time.monotonic() + 300
        while client.get(f"/v1/experiments/{exp_id}").json()["step"] < 2:
            assert time.monotonic() < deadline, client.get(f"/v1/experiments/{exp_id}").text
            time.sleep(0.5)
        assert _labelled(swarm), "the experiment runs on the nodes"
    finally:
        master.send_signal(signal.SIGKILL)
        master.wait(30)
    down = subprocess.run([*rune, "down"], env=env, cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert down.returncode == 0, down.stdout + down.stderr
    assert "swarm services" in down.stdout
    assert nothing_labelled(swarm) == []


MEDIUM_ACROSS = """
name: medium-across
environment: {preset: indoor}
mode: realtime
time_limit_s: 600
network: {medium: per_receiver, forwarding: [rb01, rb03, rb04]}
robots:  # side by side, far from their goals; rb05 out of everyone's range (indoor: ~18 m)
  - {id: rb01, priority: 1, source: [0.0, 0.0], destination: [0.0, 280.0]}
  - {id: rb02, priority: 2, source: [4.0, 0.0], destination: [4.0, 280.0]}
  - {id: rb03, priority: 3, source: [8.0, 0.0], destination: [8.0, 280.0]}
  - {id: rb04, priority: 4, source: [12.0, 0.0], destination: [12.0, 280.0]}
  - {id: rb05, priority: 5, source: [300.0, 0.0], destination: [300.0, 280.0]}
  - {id: rb06, priority: 6, source: [-4.0, 0.0], destination: [-4.0, 280.0]}
"""
#: rb01 broadcasts from node1; its receivers: rb02 on node1, rb03 and rb05 on node2, rb04 and
#: rb06 on node3; no CONDUIT joins rb01 and rb06
MEDIUM_SPREAD = rune_definition(
    {"rb01": "node1", "rb02": "node1", "rb03": "node2", "rb05": "node2", "rb04": "node3",
     "rb06": "node3"},
    [(a, b) for a in ("rb01", "rb02", "rb03", "rb04", "rb05")
     for b in ("rb01", "rb02", "rb03", "rb04", "rb05") if a != b]
    + [(a, b) for a in ("rb02", "rb03", "rb04", "rb05") for b in ("rb06",)]
    + [("rb06", b) for b in ("rb02", "rb03", "rb04", "rb05")],
    map_manager="node1")
#: Counts the datagrams to port 9100 for ``argv[2]`` s: to the IPv4 group ``argv[1]`` (joined on
#: the interface of ``argv[3]``; ``-``: none, a broadcast) or to IPv6's all-nodes ``ff02::1``
#: (every interface is in it). Each carries its send time: one-way delays (one kernel, one
#: clock).
HEAR_STAMPED = """
import json, socket, statistics, sys, time
v6 = sys.argv[1] == "ff02::1"
s = socket.socket(socket.AF_INET6 if v6 else socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("::" if v6 else "", 9100))
if not v6 and sys.argv[1] != "-":
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                 socket.inet_aton(sys.argv[1]) + socket.inet_aton(sys.argv[3]))
s.settimeout(0.2)
end, delays = time.monotonic() + float(sys.argv[2]), []
while time.monotonic() < end:
    try:
        data = s.recv(64)
    except OSError:
        continue
    delays.append((time.time() - float(data)) * 1e3)
p50 = statistics.median(delays) if delays else None
open("/tmp/heard", "w").write(json.dumps({"n": len(delays), "p50_ms": p50}))
"""
#: ``argv[2]`` datagrams to ``argv[1]`` (IPv4 broadcast or group, or IPv6 link-local
#: multicast), out of the interface of ``argv[3]`` (IPv4) named ``argv[4]``.
SAY_STAMPED = """
import socket, sys, time
if ":" in sys.argv[1]:
    s = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    index = socket.if_nametoindex(sys.argv[4])
    s.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_IF, index)
    s.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, 1)
    to = (sys.argv[1], 9100, 0, index)
else:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(sys.argv[3]))
    to = (sys.argv[1], 9100)
for i in range(int(sys.argv[2])):
    s.sendto(repr(time.time()).encode(), to)
    time.sleep(0.003)
"""


def test_the_medium_spans_nodes_each_receiver_with_its_own_pairs_delta_q(swarm, testbed):
    """The per-receiver medium across three nodes (``channel.shaper.span``):

    * a subnet broadcast, an IPv4 multicast and an IPv6 link-local multicast (``ff02::1``)
      from node1 reach receivers on node1, node2 and node3, each with its own pair's loss
      (binomial, 99 % over all nine counts) and delay; one out of range and one no CONDUIT
      joins hear nothing;
    * unicast crosses nodes with the pair's ΔQ both ways;
    * forwarding robots on three nodes relay rb01 → rb03 → rb04, each hop with its own ΔQ;
    * a forwarding robot that flushes its own CONDUIT table still reaches no space it has
      none to."""
    sent = 600
    pairs = {"rb02": (0.1, 5.0), "rb03": (0.3, 15.0), "rb04": (0.5, 30.0)}
    node_of = {"rb01": "node1", "rb02": "node1", "rb03": "node2", "rb05": "node2",
               "rb04": "node3", "rb06": "node3"}

    async def measure(run) -> None:
        overrides = {("rb01", r): DeltaQ(loss, delay_ms, 0.0, 20e6)
                     for r, (loss, delay_ms) in pairs.items()}
        overrides[("rb03", "rb01")] = DeltaQ(0.0, 15.0, 0.0, 20e6)
        overrides |= {(a, b): DeltaQ(0.0, 10.0, 0.0, 20e6)
                      for a, b in (("rb03", "rb04"), ("rb04", "rb03"))}
        results.update(await probed_with(run, overrides, probe))

    def probe(run) -> dict:
        c = {s: t.container_id for s, t in run.site.cluster.tasks.items()}
        ip = {s: a.experiment_ip for s, a in run.directory.items()}
        subnet_broadcast = str(ipaddress.ip_interface(f"{ip['rb01']}/{BLOCK_PREFIX}")
                               .network.broadcast_address)
        shown = swarm["node1"].containers.get(c["rb01"]).exec_run(
            ["ip", "-o", "-4", "addr", "show"]).output.decode()
        ifname = next(line.split()[1] for line in shown.splitlines()
                      if f" {ip['rb01']}/" in line)
        out: dict = {"heard": {}}
        for dst, group in ((subnet_broadcast, "-"), ("239.7.7.7", "239.7.7.7"),
                           ("ff02::1", "ff02::1")):
            for r in ("rb02", "rb03", "rb04", "rb05", "rb06"):
                _exec(swarm[node_of[r]], c[r], HEAR_STAMPED, group, "6", ip[r], detach=True)
            time.sleep(1.0)
            _exec(swarm["node1"], c["rb01"], SAY_STAMPED, dst, str(sent), ip["rb01"], ifname,
                  parse=False)
            time.sleep(6.0)
            out["heard"][dst] = {}
            for r in ("rb02", "rb03", "rb04", "rb05", "rb06"):
                got = swarm[node_of[r]].containers.get(c[r]).exec_run(["cat", "/tmp/heard"])
                out["heard"][dst][r] = json.loads(got.output)
        _exec(swarm["node2"], c["rb03"], ECHO, detach=True)
        time.sleep(0.5)
        out["rtt"] = _exec(swarm["node1"], c["rb01"], PROBE, ip["rb03"], "400", "0.004")
        # a relay across the nodes: rb01 (node1) → rb04 (node3) through rb03 (node2), their
        # own pair cut; static routes, as a routing daemon would install them
        for a, b in (("rb01", "rb04"), ("rb04", "rb01")):
            run.deltaq.set_override(a, b, DeltaQ(1.0, 0.0, 0.0, 20e6))
        for robot, far in (("rb01", "rb04"), ("rb04", "rb01")):
            routed = swarm[node_of[robot]].containers.get(c[robot]).exec_run(
                ["ip", "route", "add", f"{ip[far]}/32", "via", ip["rb03"]])
            assert routed.exit_code == 0, routed.output
        step = run.engine.status.step
        while run.engine.status.step < step + 2:
            time.sleep(0.1)
        _exec(swarm["node3"], c["rb04"], ECHO, detach=True)
        time.sleep(0.5)
        out["relay"] = _exec(swarm["node1"], c["rb01"], PROBE, ip["rb04"], "400", "0.004")
        # the forwarding rb01 flushes its own CONDUIT table: the guard on node1's bridge of the
        # management overlay still keeps it from rb06 (no CONDUIT) on node3, and the medium
        # keeps it from rb06 on the experiment network
        mgmt = {s: a.management_ip for s, a in run.directory.items()}
        _exec(swarm["node3"], c["rb06"], RECEIVE_LABELLED, detach=True)
        flushed = swarm["node1"].containers.get(c["rb01"]).exec_run(["nft", "flush", "ruleset"])
        assert flushed.exit_code == 0, flushed.output
        time.sleep(0.5)
        out["stranger"] = stranger_heard((swarm["node1"], c["rb01"]),
                                         (swarm["node3"], c["rb06"]), ip["rb06"], mgmt["rb06"])
        return out

    results: dict = {}
    body = ExperimentCreate(scenario_text=MEDIUM_ACROSS, definition_text=MEDIUM_SPREAD)
    run = run_to_the_end(testbed, body, measure)
    assert run.state == "stopped", run.why
    level = 1 - 0.01 / (len(pairs) * len(results["heard"]))  # 99 % over every count
    for dst, heard in results["heard"].items():
        print(f"\n{dst} from rb01 on node1, {sent} sent: " + ", ".join(
            f"{r} ({node_of[r]}) {h['n']}" + (f", p50 {h['p50_ms']:.2f} ms" if h["n"] else "")
            for r, h in heard.items()))
        for r, (loss, delay_ms) in pairs.items():
            lo, hi = binomial_acceptance(sent, 1 - loss, level)
            assert lo <= heard[r]["n"] <= hi, (dst, r, heard[r], (lo, hi))
            assert abs(heard[r]["p50_ms"] - delay_ms) <= 2.0, (dst, r, heard[r])
        assert heard["rb05"]["n"] == 0, "out of range: nothing"
        assert heard["rb06"]["n"] == 0, "no CONDUIT: nothing"
    rtt = results["rtt"]
    lost = rtt["sent"] - rtt["received"]
    lo, hi = binomial_acceptance(rtt["sent"], 0.3)
    print(f"rb01 (node1) ⇄ rb03 (node2) unicast: RTT p50 {rtt['p50']:.2f} ms (want 30), "
          f"lost {lost}/{rtt['sent']} (99 % interval {lo}..{hi})")
    assert abs(rtt["p50"] - 30.0) <= 3.0
    assert lo <= lost <= hi
    relay = results["relay"]
    lost = relay["sent"] - relay["received"]
    print(f"rb01 (node1) → rb03 (node2) → rb04 (node3) relayed: RTT p50 {relay['p50']:.2f} ms "
          f"(want 15 + 10 + 10 + 15 = 50), lost {lost}/{relay['sent']} (99 % interval "
          f"{lo}..{hi}: delivery 0.7 · 1 · 1 · 1)")
    assert abs(relay["p50"] - 50.0) <= 4.0
    assert lo <= lost <= hi
    assert results["stranger"] == [], "no CONDUIT, no traffic, on either network, flushed or not"
    assert nothing_labelled(swarm) == []


def test_a_node_that_crashes_mid_run_fails_its_spaces_and_the_run_finishes(swarm, testbed):
    async def crash_node3(run) -> None:
        while run.engine is None or run.engine.status.step < 8:
            assert not run.over, run.why
            await asyncio.sleep(0.2)
        done = await asyncio.to_thread(cluster, "crash", "3")
        assert done.returncode == 0, done.stderr
        step = run.engine.status.step
        while run.engine.status.step < step + 20:  # the others step on
            assert not run.over, run.why
            await asyncio.sleep(0.2)
        run.stop("enough after the crash")

    body = ExperimentCreate(scenario_text=FIDELITY, definition_text=PAIR_AND_STRANGER)
    run = run_to_the_end(testbed, body, crash_node3)
    meta = json.loads((run.folder / "run.json").read_text())
    assert meta["state"] == "stopped", meta["why"]
    assert set(meta["nodes_lost"]) == {"node3"}
    assert {"rb02", "rb03"} <= set(run.barrier.failed) and "rb01" not in run.barrier.failed
    assert all("node node3 lost" in run.barrier.failed[s] for s in ("rb02", "rb03"))
    lost = [e for e in run.log.events if e["event"] == "node_lost"]
    assert lost and lost[0]["node"] == "node3" and set(lost[0]["spaces"]) == {"rb02", "rb03"}
    summary = json.loads((run.folder / "summary.json").read_text())
    assert summary["steps"] > 28
    assert set(summary["nodes_lost"]) == {"node3"}
    assert set(summary["nodes_lost"]["node3"]["spaces"]) == {"rb02", "rb03"}
    assert nothing_labelled({n: swarm[n] for n in ("node1", "node2")}) == []
