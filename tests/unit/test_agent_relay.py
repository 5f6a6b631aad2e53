"""The barrier relayed through a node's agent, and the master–agent wire, without a swarm.

The relay is the agent's face of the barrier to its node's spaces (``RelayBarrier``) and the
master's per-node link to it (``AgentLink``): one message up when the node's spaces are all in,
one message down with every release. The step's ΔQ changes travel as packed arrays.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time

import numpy as np
from polling import within

from channel.deltaq import DeltaQMatrix
from rune_master.site.swarm import agent, wire
from rune_master.site.swarm.agent import RelayBarrier
from rune_master.site.swarm.cluster import AgentLink
from rune_master.step.barrier import Frame, StepBarrier
from runespace.protocol import Release, Stop, WorldReport


def test_a_nodes_arrivals_go_up_in_one_message_once_all_are_in():
    async def scenario():
        sent: list[dict] = []
        relay = RelayBarrier({"rb01", "rb02", "map_manager"}, lambda m: sent.append(json.loads(m)))
        got: dict[str, Frame] = {}
        world = WorldReport(positions={"rb01": (1.0, 2.0)})
        relay.arrive_nowait("rb01", 3, None, lambda f: got.setdefault("rb01", f))
        relay.arrive_nowait("map_manager", 3, world, lambda f: got.setdefault("map_manager", f))
        assert sent == []  # rb02 is not in yet
        relay.arrive_nowait("rb02", 3, None, lambda f: got.setdefault("rb02", f))
        (up,) = sent
        assert up["type"] == "arrived" and up["step"] == 3
        assert sorted(up["spaces"]) == ["map_manager", "rb01", "rb02"]
        assert WorldReport.model_validate_json(up["reports"]["map_manager"]) == world
        everyone = Release(step=3, t=0.75, step_s=0.25).to_json().decode()
        special = Release(step=3, t=0.75, step_s=0.25, connected=[("rb01", "rb02")])
        relay.release(["rb01", "rb02", "map_manager"], everyone,
                      {"map_manager": special.to_json().decode()})
        assert got["rb01"].message == Release(3, 0.75, 0.25) and got["rb01"] is got["rb02"]
        assert got["map_manager"].message.connected == [("rb01", "rb02")]

    asyncio.run(scenario())


def test_a_late_space_does_not_hold_its_node_back_and_a_gone_one_is_said(monkeypatch):
    monkeypatch.setattr(agent, "PARTIAL_AFTER_S", 0.1)  # the module's 1 s, shortened

    async def scenario():
        sent: list[dict] = []
        went_up = asyncio.Event()

        def send(message: str) -> None:
            sent.append(json.loads(message))
            went_up.set()

        relay = RelayBarrier({"rb01", "rb02"}, send)
        loop = asyncio.get_running_loop()
        first = loop.time()
        relay.arrive_nowait("rb01", 0, None, lambda f: None)
        assert sent == []  # rb02 may still come
        await within(went_up.wait(), 5, "the partial arrival to go up")
        # what is in goes up once PARTIAL_AFTER_S has passed since the first arrival
        assert loop.time() - first >= 0.1 - 1e-6  # (the loop may fire a clock tick early)
        assert [m["spaces"] for m in sent] == [["rb01"]]
        relay.disconnect("rb02", "connection closed")
        assert sent[-1] == {"type": "gone", "space": "rb02", "why": "connection closed"}
        relay.arrive_nowait("rb01", 1, None, lambda f: None)  # alone now: at once
        assert sent[-1]["type"] == "arrived" and sent[-1]["spaces"] == ["rb01"]

    asyncio.run(scenario())


def test_a_stop_ends_every_wait_and_every_later_arrival():
    async def scenario():
        relay = RelayBarrier({"rb01", "rb02", "rb03"}, lambda m: None)
        got: dict[str, Frame] = {}
        relay.arrive_nowait("rb01", 5, None, lambda f: got.setdefault("rb01", f))
        assert relay.stop_space("rb01", "one at a time") and got["rb01"].stop
        assert not relay.stop_space("rb02", "one at a time")  # not waiting: nothing to do now
        relay.arrive_nowait("rb03", 5, None, lambda f: got.setdefault("rb03", f))
        stop = Stop(reason="over").to_json().decode()
        relay.release(["rb03"], stop, {})
        assert got["rb03"].stop
        relay.arrive_nowait("rb02", 6, None, lambda f: got.setdefault("rb02", f))
        assert got["rb02"].message == Stop(reason="over")

    asyncio.run(scenario())


class FakeConnection:
    def __init__(self) -> None:
        self.sent: list[str | bytes] = []
        self.sent_one = asyncio.Event()

    async def send(self, message: str | bytes) -> None:
        self.sent.append(message)
        self.sent_one.set()


def test_the_master_answers_a_node_with_one_message_for_all_its_spaces():
    async def scenario():
        barrier = StepBarrier(["map_manager", "rb01", "rb02"])
        ws = FakeConnection()
        link = AgentLink("node2", ws, {"type": "hello"})  # type: ignore[arg-type]
        link.barrier = barrier
        world = WorldReport(positions={"rb01": (0.0, 0.0), "rb02": (5.0, 0.0)})
        link._arrived({"type": "arrived", "step": 0, "spaces": ["map_manager", "rb01", "rb02"],
                       "reports": {"map_manager": world.model_dump_json()}})
        gathered = await barrier.gather(0, 1.0)
        assert gathered.reports["map_manager"] == world and gathered.reports["rb01"] is None
        special = {"map_manager": Release(step=0, t=0.0, step_s=0.25, connected=[])}
        barrier.release(0, 0.0, 0.25, special)
        assert ws.sent == []  # the flush runs after the release loop, once for all
        await within(ws.sent_one.wait(), 5, "the release to go down to the node")
        (down,) = ws.sent
        message = json.loads(down)
        assert message["type"] == "release" and sorted(message["spaces"]) == [
            "map_manager", "rb01", "rb02"]
        assert json.loads(message["everyone"])["connected"] is None
        assert json.loads(message["special"]["map_manager"])["connected"] == []

    asyncio.run(scenario())


def test_a_steps_changes_land_in_the_agents_copy_of_the_matrix():
    nodes = ("rb01", "rb02", "rb03")
    rng = np.random.default_rng(0)
    full = DeltaQMatrix(nodes, rng.random((3, 3)), rng.random((3, 3)) * 50, rng.random((3, 3)),
                        rng.random((3, 3)) * 1e7, rng.random((3, 3)) > 0.3)
    i, j = np.array([0, 2]), np.array([1, 0])
    header, payload = wire.decode(wire.binary("shape", wire.pack_changes(full, i, j), step=7))
    assert header == {"type": "shape", "step": 7}
    copy = wire.NodeMatrix(nodes).update(payload)
    for a, b in zip(i, j, strict=True):
        assert copy.delta_q(nodes[a], nodes[b]) == full.delta_q(nodes[a], nodes[b])
    assert not copy.linked[1, 2], "pairs no change named stay without a link"


def test_spaces_stop_one_at_a_time_the_map_manager_first_those_mid_step_waited_for_last():
    from rune_master.site.node import stop_one_at_a_time

    SPACE_EXIT_TIMEOUT_S = 0.3  # the run's Timeouts.space_exit_s, shortened
    told, waited, stopped, progress = [], [], [], []

    def wait_stopped(space: str, timeout_s: float) -> bool:
        waited.append((space, timeout_s))
        if space == "rb04":  # mid-step and hung: it takes its whole timeout
            time.sleep(timeout_s)  # the fake engine's wait running out, not a wait of the test
            return False
        return space != "rb03"  # rb03 hangs at the barrier

    asyncio.run(stop_one_at_a_time(
        ["map_manager", "rb02", "rb01", "rb03", "rb04", "rb05"], {"rb01", "rb02", "rb03",
                                                                  "rb04", "rb05"},
        tell=lambda s: told.append(s) or s not in ("rb01", "rb04", "rb05"),  # mid-step
        wait_stopped=wait_stopped,
        stopped=stopped.append, progress=lambda what, d, t: progress.append((d, t)),
        exit_timeout_s=SPACE_EXIT_TIMEOUT_S))
    assert told == ["map_manager", "rb02", "rb01", "rb03", "rb04", "rb05"]
    # those mid-step take their Stop when they arrive: waited for once the others are done,
    # said stopped (their logs copied) only once they have exited, with one timeout for all
    assert [s for s, _ in waited] == ["map_manager", "rb02", "rb03", "rb01", "rb04", "rb05"]
    assert [t for _, t in waited][:3] == [SPACE_EXIT_TIMEOUT_S] * 3
    assert waited[-1][1] < 0.1, "rb04 spent the timeout of those told mid-step"
    assert stopped == ["map_manager", "rb02", "rb01", "rb05"], "only what has exited"
    assert progress == [(i, 6) for i in range(1, 7)]


def test_the_next_robot_leaves_the_experiment_network_while_the_space_before_it_exits():
    from rune_master.site.node import Detach, stop_one_at_a_time

    events: list[tuple[str, str]] = []
    lock = threading.Lock()
    taken_off = {s: threading.Event() for s in ("rb01", "rb02", "rb03", "rb04")}
    # the exit during which the next robot is taken off (rb02 is mid-step, not at the
    # barrier: it keeps its endpoint, and rb03 is taken off only once rb02 is out of the way)
    alongside = {"map_manager": "rb01", "rb03": "rb04"}
    mid_step = {"rb02"}

    def note(what: str, space: str) -> None:
        with lock:
            events.append((what, space))

    def off(space: str) -> None:
        # the fake engine's disconnect takes a while, as the engine's does: an exit that did
        # not overlap it, or a Stop sent before it ended, shows in the order of the events
        time.sleep(0.02)
        note("off", space)
        taken_off[space].set()

    def wait_stopped(space: str, timeout_s: float) -> bool:
        if space in alongside:
            assert taken_off[alongside[space]].wait(2.0), f"not taken off during {space}'s exit"
        note("exited", space)
        return True

    asyncio.run(stop_one_at_a_time(
        ["map_manager", "rb01", "rb02", "rb03", "rb04"], {"rb01", "rb02", "rb03", "rb04"},
        tell=lambda s: note("told", s) or s not in mid_step, wait_stopped=wait_stopped,
        detach=Detach(waiting=lambda s: s not in mid_step, off=off)))
    offs = [s for what, s in events if what == "off"]
    assert offs == ["rb01", "rb03", "rb04"], "every robot at the barrier, none mid-step"
    for robot in offs:
        assert events.index(("off", robot)) < events.index(("told", robot)), events
    for space, robot in alongside.items():
        assert events.index(("off", robot)) < events.index(("exited", space)), events
    # rb03 was not taken off ahead, behind rb02 with its endpoint, but at its own turn
    assert events.index(("off", "rb03")) > events.index(("told", "rb02")), events


class _RecordingLink:
    """An agent's link that applies what it is sent to its own copy of the matrix."""

    def __init__(self, node: str, robots: tuple[str, ...]) -> None:
        self.node = node
        self.copy = wire.NodeMatrix(robots)
        self.closed = asyncio.Event()
        self.sent = 0

    def send(self, message: bytes) -> None:
        header, payload = wire.decode(message)
        assert header["type"] == "shape"
        self.copy.update(payload)
        self.sent += 1

    async def expect(self, kind, timeout):
        return {"changed": 0, "ms": 0.1}, b""


def test_every_agents_copy_quantises_as_the_masters_matrix_for_its_own_senders():
    """Cluster.shape sends each node only its senders' changed pairs, found over the links
    (LinkChanges): after every step, each agent's copy of the matrix quantises, row for row of
    its robots, to what the whole step's quantisation gives; unchanged steps send nothing."""
    from channel.shaper.base import quantise_step
    from rune_master.site.placement import Node, Placement
    from rune_master.site.swarm.cluster import Cluster

    robots = tuple(f"rb{k:02d}" for k in range(1, 13))
    placement = Placement(of={r: ("n1", "n2", "n3")[k % 3] for k, r in enumerate(robots)},
                          local="n1")
    nodes = [Node(h) for h in ("n1", "n2", "n3")]
    cluster = Cluster(None, "e1", placement, nodes, robots, None, lambda event: None)
    cluster.links = {h: _RecordingLink(h, robots) for h in ("n1", "n2", "n3")}
    rng = np.random.default_rng(3)
    n = len(robots)
    linked = rng.random((n, n)) > 0.5
    loss, delay = rng.random((n, n)) * 0.2, rng.random((n, n)) * 40
    for step in range(12):
        moved = rng.random((n, n)) < 0.2  # a fifth of the pairs change a step
        linked = np.where(moved, rng.random((n, n)) > 0.5, linked)
        loss = np.where(moved, rng.random((n, n)) * 0.2, loss)
        delay = np.where(moved, rng.random((n, n)) * 40, delay)
        np.fill_diagonal(linked, False)
        matrix = DeltaQMatrix(robots, loss, delay, delay / 10, np.full((n, n), 5e6), linked)
        asyncio.run(cluster.shape(matrix, set(robots)))
        want = quantise_step(matrix)
        for h, link in cluster.links.items():
            rows = [k for k, r in enumerate(robots) if placement.of[r] == h]
            assert (quantise_step(link.copy)[rows] == want[rows]).all(), (step, h)
            others = [k for k in range(n) if k not in rows]
            assert not link.copy.linked[others].any(), "a node is sent only its senders' pairs"
    sent = {h: link.sent for h, link in cluster.links.items()}
    asyncio.run(cluster.shape(matrix, set(robots)))  # the same step again: nothing to send
    assert {h: link.sent for h, link in cluster.links.items()} == sent
