"""Robots out of the run (failed or killed): stopped where they are in the Map Manager's world,
a body others run into and see as a static disc, with the radio off; the release that names
them; the Map Manager's step that stops them, forgets their connection and tells the others."""

from __future__ import annotations

import json
import socket
import threading

import numpy as np
import pytest
import yaml

from mapmanager.management import ManagementServer
from mapmanager.space import MapManagerSpace
from mapmanager.world import Obstacles, World
from rune_master.definitions import parse_scenario
from runespace.messages import (
    HardwareFrame,
    RobotManagementMessage,
    Settings,
    decode,
    to_robot,
)
from runespace.protocol import Release, SpaceAddress, SpaceConfig, WorldReport, decode_to_space

STEP_S = 0.25


def world(positions, destinations, *, vmax=0.5, radius=1.0, leave=True,
          visual_range=10.0) -> World:
    n = len(positions)
    obs = Obstacles(ids=[], radius=np.zeros(0), start=np.zeros((0, 2)))
    return World(ids=[f"r{i}" for i in range(n)], position=np.array(positions, dtype=float),
                 destination=np.array(destinations, dtype=float), vmax=np.full(n, vmax),
                 radius=np.full(n, radius), obstacles=obs, visual_range=visual_range,
                 leave_on_arrival=leave)


def run(w: World, steps: int, k0: int = 0):
    """Advance ``steps`` steps from step ``k0``; every collision begun, every arrival."""
    collisions, arrivals = [], []
    for k in range(k0, k0 + steps):
        c, a = w.advance(k * STEP_S, (k + 1) * STEP_S)
        collisions += c
        arrivals += a
    return collisions, arrivals


# -- the world ------------------------------------------------------------------------------
def test_a_stopped_robot_stays_where_it_is_while_another_passes():
    w = world([(0, 0), (0, 5)], [(10, 0), (10, 5)])
    w.set_trajectory(0, np.array([[0, 0, 0], [20, 10, 0]]))
    w.set_trajectory(1, np.array([[0, 0, 5], [20, 10, 5]]))
    run(w, 8)  # 2 s: both at x = 1
    assert w.stop_robots(["r1", "nobody", "r1"]) == [1]
    assert w.stop_robots(["r1"]) == []  # idempotent
    here = w.position[1].copy()
    assert here == pytest.approx([1.0, 5.0])
    assert w.trajectory(1) is None and w.targets(100.0)[1].tolist() == here.tolist()
    w.set_trajectory(1, np.array([[2, 1, 5], [22, 11, 5]]))  # a late report: not taken
    _, arrivals = run(w, 80, k0=8)
    assert arrivals == [0] and w.arrived.tolist() == [True, False]
    assert w.position[1].tolist() == here.tolist() and w.velocity[1].tolist() == [0.0, 0.0]
    assert w.stopped.tolist() == [False, True] and w.present.tolist() == [False, True]
    assert w.present_positions() == {"r1": (1.0, 5.0)}
    assert w.present_velocities() == {"r1": (0.0, 0.0)}


def test_running_into_a_stopped_robot_is_one_collision():
    w = world([(-10, 0), (0, 0)], [(10, 0), (0, 30)], vmax=1.0)
    w.stop_robots(["r1"])
    w.set_trajectory(0, np.array([[0, -10, 0], [20, 10, 0]]))  # straight through it
    collisions, _ = run(w, 80)
    assert [(c.a, c.b) for c in collisions] == [("r0", "r1")]
    assert collisions[0].reach == 2.0 and w.collisions == 1
    assert w.position[1].tolist() == [0.0, 0.0]


def test_a_stopped_robot_that_stands_in_the_way_of_a_moving_one_is_a_collision_too():
    w = world([(0, 0), (-5, 0)], [(0, 30), (10, 0)], vmax=1.0)
    w.set_trajectory(0, np.array([[0, 0, 0], [30, 0, 30]]))
    w.stop_robots(["r0"])  # stopped before it moved away; r1 comes along
    w.set_trajectory(1, np.array([[0, -5, 0], [15, 10, 0]]))
    collisions, _ = run(w, 60)
    assert len(collisions) == 1 and {collisions[0].a, collisions[0].b} == {"r0", "r1"}


def test_a_stopped_robot_is_seen_once_when_it_comes_within_the_visual_range():
    w = world([(0, 0), (20, 0), (100, 100)], [(40, 0), (20, 30), (100, 0)])
    assert w.sense_stopped(0.0) == []  # nothing stopped: nothing to see
    w.stop_robots(["r1"])
    w.set_trajectory(0, np.array([[0, 0, 0], [80, 40, 0]]))  # 0.5 m/s towards it
    seen = []
    for k in range(120):
        t = k * STEP_S
        seen += [(t, s) for s in w.sense_stopped(t)]
        assert w.sense_obstacles(t) == []  # not an obstacle of the scenario
        w.advance(t, t + STEP_S)
    assert len(seen) == 1
    t, s = seen[0]
    assert (s.robot, s.stopped) == (0, 1) and 10 - 0.125 < s.gap <= 10.0
    assert s.distance == pytest.approx(s.gap + 1.0)
    assert t == pytest.approx(18.0)  # x = 9: gap 20 - 9 - 1 = 10


def test_a_robot_already_in_range_sees_it_at_once_and_a_stopped_one_sees_nothing():
    w = world([(0, 0), (5, 0), (3, 3)], [(9, 9), (9, 8), (9, 7)])
    w.stop_robots(["r1", "r2"])
    assert sorted((s.robot, s.stopped) for s in w.sense_stopped(0.0)) == [(0, 1), (0, 2)]
    assert w.sense_stopped(0.25) == []


def test_a_stopped_robot_leaves_the_neighbourhood_after_the_timeout_and_never_comes_back():
    w = world([(0, 0), (5, 0), (9, 0)], [(1, 1), (2, 2), (3, 3)])
    w.neighbour_timeout_steps = 3
    pairs = [("r0", "r1"), ("r1", "r0"), ("r0", "r2"), ("r2", "r0")]
    assert len(w.neighbourhood(pairs)[0]) == 4
    w.stop_robots(["r1"])
    for _ in range(2):  # its link is down (whatever the pairs say): held until the timeout
        assert w.neighbourhood(pairs) == ([], [])
    assert sorted(w.neighbourhood(pairs)[1]) == [(0, 1), (1, 0)]
    for _ in range(3):
        assert w.neighbourhood(pairs) == ([], [])
    assert w.neighbours[0].tolist() == [False, False, True]


def test_a_robot_that_arrived_and_left_the_field_is_not_stopped():
    w = world([(0, 0)], [(0.5, 0)], leave=True)
    w.set_trajectory(0, np.array([[0, 0, 0], [1, 0.5, 0]]))
    run(w, 8)
    assert w.stop_robots(["r0"]) == [] and not w.stopped[0] and not w.present[0]
    assert w.present_positions() == {}


# -- the release ----------------------------------------------------------------------------
def test_release_carries_the_robots_out_of_the_run():
    release = Release(step=3, t=0.75, step_s=0.25, connected=[("a", "b")], out=["rb02"])
    assert decode_to_space(release.to_json()) == release
    assert json.loads(release.to_json())["out"] == ["rb02"]
    empty = Release(step=3, t=0.75, step_s=0.25, out=[])
    assert decode_to_space(empty.to_json()).out == []
    old = b'{"type": "release", "step": 3, "t": 0.75, "step_s": 0.25, "connected": [["a", "b"]]}'
    assert decode_to_space(old) == Release(3, 0.75, 0.25, [("a", "b")])
    assert decode_to_space(b'{"type": "release", "step": 0, "t": 0, "step_s": 0.25}').out is None


# -- the management server ------------------------------------------------------------------
SETTINGS = {r: Settings(id=r, radius=1.0, priority=i, source=(0, i), destination=(9, i),
                        max_velocity=0.5) for i, r in enumerate(("rb01", "rb02"))}


def test_a_forgotten_robot_is_not_waited_for_and_may_not_come_back():
    logs: list[tuple[str, dict]] = []
    srv = ManagementServer("127.0.0.1", 0, SETTINGS, lambda e, **k: logs.append((e, k)))
    port = srv.listener.getsockname()[1]
    clients = {}
    try:
        accept = threading.Thread(target=srv.accept_all, args=(5.0,))
        accept.start()
        for rid in SETTINGS:
            sock = socket.create_connection(("127.0.0.1", port), timeout=5)
            sock.sendall(json.dumps({"kind": "hello", "id": rid, "protocol": 1}).encode() + b"\n")
            clients[rid] = (sock, sock.makefile("rb"))
        accept.join()
        for _, reader in clients.values():
            reader.readline()  # its settings
        srv.forget("rb02")  # connected, but silent (a paused container)
        srv.forget("rb02")
        assert sorted(srv.robots) == ["rb01"] and srv.forgotten == {"rb02"}
        assert [k for e, k in logs if e == "robot_forgotten"] == [{"robot": "rb02",
                                                                  "connected": True}]
        assert clients["rb02"][1].readline() == b""  # its connection is closed
        assert not srv.send("rb02", b'{"kind":"hardware"}')
        clients["rb01"][0].sendall(b'{"kind":"report","id":"rb01","step":0}\n')
        reports, late = srv.collect(0, 5.0)
        assert [r.id for r in reports] == ["rb01"] and late == []
        again = socket.create_connection(("127.0.0.1", port), timeout=5)
        again.sendall(b'{"kind":"hello","id":"rb02","protocol":1}\n')
        srv.collect(1, 0.3)  # serves the new connection: the hello is refused
        assert again.makefile("rb").readline() == b""
        assert sorted(srv.robots) == ["rb01"]
        again.close()
    finally:
        for sock, _ in clients.values():
            sock.close()
        srv.close()


# -- the Map Manager's step -----------------------------------------------------------------
class FakeServer:
    """What MapManagerSpace asks of its ManagementServer, without sockets; frames are decoded
    as a robot decodes them."""

    def __init__(self) -> None:
        self.sent: dict[str, list[HardwareFrame]] = {}
        self.forgotten: list[str] = []
        self.reports: list[RobotManagementMessage] = []

    def send(self, robot: str, line: bytes) -> bool:
        frame, why = decode(to_robot, line)
        assert isinstance(frame, HardwareFrame), why
        self.sent.setdefault(robot, []).append(frame)
        return robot not in self.forgotten

    def collect(self, step: int, timeout_s: float):
        reports, self.reports = self.reports, []
        return reports, []

    def forget(self, robot: str) -> None:
        if robot not in self.forgotten:
            self.forgotten.append(robot)

    def take_faulty(self) -> dict[str, str]:
        return {}


class FakeLog:
    def __init__(self) -> None:
        self.events: list[dict] = []

    def write(self, event: str, **fields) -> None:
        self.events.append({"event": event, **fields})

    def flush(self) -> None:
        pass


def _space() -> tuple[MapManagerSpace, FakeServer, FakeLog]:
    robots = [{"id": rid, "priority": i + 1, "radius": 1.0, "source": src, "destination": dst,
               "max_velocity": 0.5}
              for i, (rid, src, dst) in enumerate([("rb01", [0.0, 0.0], [30.0, 0.0]),
                                                   ("rb02", [8.0, 0.0], [8.0, 30.0]),
                                                   ("rb03", [0.0, 50.0], [30.0, 50.0])])]
    scenario = parse_scenario(yaml.safe_dump({
        "name": "t", "environment": {"preset": "indoor"}, "robots": robots, "obstacles": [],
        "step_ms": 250, "time_limit_s": 120.0, "mode": "fast", "on_arrival": "leave",
        "seed": 1, "sensors": {"visual_range": 10.0}}))
    directory = [SpaceAddress(name="map_manager", kind="map_manager", management_ip="10.0.0.1")]
    directory += [SpaceAddress(name=r["id"], kind="robot", management_ip=f"10.0.0.{i + 2}",
                               experiment_ip=f"10.1.0.{i + 2}") for i, r in enumerate(robots)]
    config = SpaceConfig(experiment="x", space="map_manager", kind="map_manager", step_s=STEP_S,
                         directory=directory, scenario=scenario.to_json())
    server, log = FakeServer(), FakeLog()
    return MapManagerSpace(config, scenario, server, log), server, log  # type: ignore[arg-type]


def test_the_map_manager_stops_a_robot_out_of_the_run_and_tells_the_others_of_it():
    space, server, log = _space()
    server.reports = [RobotManagementMessage(id="rb02", step=0,  # its last plan before it failed
                                             trajectory=[[0.0, 8.0, 0.0], [60.0, 8.0, 30.0]])]
    report = space.step(Release(step=0, t=0.0, step_s=STEP_S, out=["rb02", "not-a-robot"]))
    assert server.forgotten == ["rb02"]
    assert sorted(server.sent) == ["rb01", "rb03"]  # no frame for the stopped robot
    detect = [m for m in server.sent["rb01"][0].messages if m.type == "detect_obstacle"]
    assert len(detect) == 1
    m = detect[0]
    assert (m.node, m.id, m.radius, m.shape) == ("obstacle", "rb02", 1.0, None)
    assert [list(w) for w in m.trajectory] == [[0.0, 8.0, 0.0]]  # one waypoint: a static disc
    assert not [m for m in server.sent["rb03"][0].messages if m.type == "detect_obstacle"]
    out = [e for e in log.events if e["event"] == "robot_out"]
    assert out == [{"event": "robot_out", "step": 0, "t": 0.0, "robot": "rb02",
                    "position": [8.0, 0.0]}]
    seen = [e for e in log.events if e["event"] == "detect_obstacle"]
    assert len(seen) == 1 and seen[0]["robot"] == "rb01" and seen[0]["obstacle"] == "rb02"
    assert seen[0]["stopped_robot"] is True and seen[0]["gap"] == 7.0
    assert report.positions["rb02"] == (8.0, 0.0) and report.velocities["rb02"] == (0.0, 0.0)

    for k in range(1, 4):  # named again in every release: nothing new
        report = space.step(Release(step=k, t=k * STEP_S, step_s=STEP_S, out=["rb02"]))
    assert server.forgotten == ["rb02"] and "rb02" not in server.sent
    assert len([e for e in log.events if e["event"] in ("robot_out", "detect_obstacle")]) == 2
    assert report.positions["rb02"] == (8.0, 0.0)


def test_the_report_carries_the_plans_that_changed_in_the_step():
    """What the master's live view draws: a robot's new trajectory in the step it reported it,
    nothing of one that reported none, and nothing more the next step."""
    space, server, _ = _space()
    plan = [(0.0, 0.0, 0.0), (10.0, 5.0, 0.0), (60.0, 30.0, 0.0)]
    server.reports = [RobotManagementMessage(id="rb01", step=0, trajectory=plan),
                      RobotManagementMessage(id="rb02", step=0)]
    report = space.step(Release(step=0, t=0.0, step_s=0.25, connected=[]))
    assert report.plans == {"rb01": plan}
    assert space.step(Release(step=1, t=0.25, step_s=0.25, connected=[])).plans == {}
    # on the wire to the master and back
    assert WorldReport.model_validate_json(report.model_dump_json()).plans["rb01"][1] \
        == (10.0, 5.0, 0.0)
