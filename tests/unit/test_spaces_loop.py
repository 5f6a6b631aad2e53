"""The Map Manager and robots stepping together in one process, over real loopback sockets.

No master and no containers: the test plays the barrier (it releases every space in turn) and
the channel (two robots are "connected" when closer than a fixed range). What is real: the
management TCP connections, the UDP application messages, the planner, the world, the logs.
"""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest
import yaml

from mapmanager.management import ManagementServer
from mapmanager.space import MapManagerSpace, robot_settings
from robot.space import CPU_PARTS, RobotSpace
from rune_master.definitions import parse_scenario
from runespace.logs import JsonlLog, read_jsonl
from runespace.protocol import Release, SpaceAddress, SpaceConfig
from runespace.scenario import Scenario

STEP_S = 0.25
RANGE_M = 18.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scenario(robots: list[dict], obstacles: list[dict] = ()) -> Scenario:
    """Resolved by the master's own parser, every default filled in, as a run would be."""
    return parse_scenario(yaml.safe_dump({
        "name": "t", "environment": {"preset": "indoor"}, "robots": robots,
        "obstacles": list(obstacles), "step_ms": 250, "time_limit_s": 120.0, "mode": "fast",
        "on_arrival": "leave", "seed": 1,
        "planner": {"algorithm": 2, "K": 10, "d_min": 0.5, "D_max": 5.0, "l": 10.0, "t": 0.2},
        "sensors": {"visual_range": 10.0}}))


def _robot(rid: str, priority: int, src, dst) -> dict:
    return {"id": rid, "priority": priority, "radius": 1.0, "source": list(src),
            "destination": list(dst), "max_velocity": 0.5}


class Loop:
    """A Map Manager and its robots on 127.0.0.x, released by the test."""

    def __init__(self, scenario: Scenario, tmp_path, app_port: int) -> None:
        directory = [SpaceAddress(name="map_manager", kind="map_manager",
                                  management_ip="127.0.0.1")]
        directory += [SpaceAddress(name=r.id, kind="robot", management_ip="127.0.0.1",
                                   experiment_ip=f"127.0.0.{i + 2}")
                      for i, r in enumerate(scenario.robots)]
        self.logs = tmp_path
        port = _free_port()

        def config(space: str, kind: str) -> SpaceConfig:
            return SpaceConfig(experiment="x", space=space, kind=kind, step_s=STEP_S,
                               directory=directory, scenario=scenario.to_json())

        mm_log = JsonlLog(tmp_path / "map_manager.jsonl")
        server = ManagementServer("127.0.0.1", port, robot_settings(scenario), mm_log.write)
        accepting = threading.Thread(target=server.accept_all, args=(10.0,))
        accepting.start()
        self.robots = [RobotSpace(config(r.id, "robot"), JsonlLog(tmp_path / f"{r.id}.jsonl"),
                                  management_port=port, application_port=app_port)
                       for r in scenario.robots]
        accepting.join()
        self.mm = MapManagerSpace(config("map_manager", "map_manager"), scenario, server, mm_log)
        self.server = server

    def connected(self) -> list[tuple[str, str]]:
        w = self.mm.world
        d = np.linalg.norm(w.position[:, None] - w.position[None], axis=2)
        return [(w.ids[a], w.ids[b]) for a, b in zip(*np.nonzero(d < RANGE_M), strict=True)
                if a != b and w.present[a] and w.present[b]]

    def run(self, steps: int, early: bool = False) -> None:
        """``early``: each robot reads its frame before it is handed the release, as a robot
        does in its container (RobotSpace.await_frame between arrival and release)."""
        for k in range(steps):
            release = Release(step=k, t=k * STEP_S, step_s=STEP_S, connected=self.connected())
            mm = threading.Thread(target=self.mm.step, args=(release,))
            mm.start()
            for robot in self.robots:
                if early:
                    robot.await_frame(k)
                robot.step(Release(step=k, t=k * STEP_S, step_s=STEP_S))
            mm.join()
            if self.mm.world.arrived.all():
                return

    def log(self, space: str) -> list[dict]:
        return read_jsonl(self.logs / f"{space}.jsonl")

    def close(self) -> None:
        for r in self.robots:
            r.log.flush()
            r.app.close()
            r.link.close()
        self.mm.log.flush()
        self.server.close()


@pytest.fixture()
def app_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.2", 0))
        return s.getsockname()[1]


def test_two_robots_meet_exchange_and_the_lower_priority_one_gives_way(tmp_path, app_port):
    scenario = _scenario([_robot("rb01", 1, (-15, 0), (25, 0)),
                          _robot("rb02", 2, (15, 0), (-25, 0))])
    loop = Loop(scenario, tmp_path, app_port)
    try:
        loop.run(400)
    finally:
        loop.close()
    mm, rb01, rb02 = loop.log("map_manager"), loop.log("rb01"), loop.log("rb02")
    detect = [e for e in mm if e["event"] == "detect_neighbourhood"]
    gone = [e for e in mm if e["event"] == "disappear_neighbourhood"]
    assert {e["robot"] for e in detect} == {"rb01", "rb02"}
    assert all(e["distance"] < RANGE_M for e in detect)
    first = min(e["step"] for e in detect)
    assert first > 0, "they start out of range"
    for log in (rb01, rb02):
        before = [e for e in log if e["event"] == "step" and e["step"] < first]
        assert before and not any("sent" in e or "received" in e for e in before)
        hw = [e for e in log if e["event"] == "hardware" and e["type"] == "detect_neighbourhood"]
        assert hw and hw[0]["ip"].startswith("127.0.0.")
        assert any("received" in e for e in log if e["event"] == "step")
    replans = [e for e in rb01 if e["event"] == "step" and e.get("plan_ms") and e["step"] >= first]
    assert replans, "the lower-priority robot plans again once it knows the other"
    assert not [e for e in rb02 if e["event"] == "step" and e.get("plan_ms") and e["step"] > 0]
    assert {e["robot"] for e in gone} >= {"rb01", "rb02"}
    assert not [e for e in mm if e["event"] == "collision"]
    assert {e["robot"] for e in mm if e["event"] == "arrival"} == {"rb01", "rb02"}
    # each step line says where the robot's CPU went: the parts add up to the step's own time
    steps = [e for e in rb01 if e["event"] == "step"]
    assert list(steps[1]["cpu"]) == list(CPU_PARTS) and steps[0]["cpu"]["barrier"] is None
    for e in steps[1:]:
        own = sum(v for part, v in e["cpu"].items() if part != "barrier")
        assert own == pytest.approx(e["cpu_ms"], abs=0.01) and e["cpu"]["barrier"] >= 0
    planned = [e for e in steps if e.get("plan_ms")]
    assert max(e["cpu"]["update"] for e in planned) > max(e["cpu"]["send"] for e in planned)


def test_a_robot_sees_an_obstacle_within_its_visual_range_and_goes_round(tmp_path, app_port):
    obstacle = {"id": "obs01", "radius": 1.0, "position": [20.0, 0.0]}
    loop = Loop(_scenario([_robot("rb01", 1, (0, 0), (35, 0))], [obstacle]), tmp_path, app_port)
    try:
        loop.run(400)
    finally:
        loop.close()
    mm, rb = loop.log("map_manager"), loop.log("rb01")
    seen = [e for e in mm if e["event"] == "detect_obstacle"]
    assert len(seen) == 1 and seen[0]["gap"] <= 10.0
    k = seen[0]["step"]
    before = next(e for e in rb if e["event"] == "step" and e["step"] == k - 1)
    assert 20.0 - before["position"][0] - 1.0 > 10.0, "not seen before it was in range"
    assert any(e["event"] == "step" and e["step"] == k and e.get("plan_ms") for e in rb)
    assert not [e for e in mm if e["event"] == "collision"]
    assert [e["robot"] for e in mm if e["event"] == "arrival"] == ["rb01"]


def test_refreshes_go_only_to_neighbours_that_give_way(tmp_path, app_port):
    """Side by side on parallel lanes, never in each other's way: the higher-priority robot
    refreshes its plan to the lower one every few steps; the lower one, once it has heard the
    other's priority, sends only when its own plan changes."""
    scenario = _scenario([_robot("rb01", 1, (0, 0), (30, 0)), _robot("rb02", 2, (0, 6), (30, 6))])
    loop = Loop(scenario, tmp_path, app_port)
    try:
        loop.run(40)
    finally:
        loop.close()

    def sends(log: list[dict], to: str) -> list[int]:
        return [e["step"] for e in log if e["event"] == "step" and to in e.get("sent", {})]

    down, up = sends(loop.log("rb02"), "rb01"), sends(loop.log("rb01"), "rb02")
    assert len(down) >= 40 // 4 - 1, "the higher-priority robot refreshes every 4 steps"
    assert len(up) <= 3, f"the lower-priority robot sent at steps {up}: not only on change"


def test_a_robot_that_reads_its_frame_before_its_release_steps_as_one_that_does_not(
        tmp_path, app_port):
    scenario = _scenario([_robot("rb01", 1, (-15, 0), (25, 0)),
                          _robot("rb02", 2, (15, 0), (-25, 0))])
    logs = {}
    for early in (False, True):
        folder = tmp_path / ("early" if early else "late")
        folder.mkdir()
        loop = Loop(scenario, folder, app_port)
        try:
            loop.run(400, early=early)
        finally:
            loop.close()
        logs[early] = {s: loop.log(s) for s in ("map_manager", "rb01", "rb02")}
    for early, log in logs.items():
        assert {e["robot"] for e in log["map_manager"] if e["event"] == "arrival"} == {
            "rb01", "rb02"}, early
        assert not [e for e in log["map_manager"] if e["event"] == "collision"]
        for rb in ("rb01", "rb02"):
            assert not [e for e in log[rb] if e["event"] == "frame_missing"]
    # rb02 ranks higher and never gives way: the same path whichever way it reads
    steps = {early: [e["position"] for e in log["rb02"] if e["event"] == "step"]
             for early, log in logs.items()}
    assert steps[True] == steps[False]


def test_a_robot_whose_map_manager_is_gone_leaves_the_frame_to_its_step(tmp_path, app_port):
    loop = Loop(_scenario([_robot("rb01", 1, (0, 0), (10, 0))]), tmp_path, app_port)
    try:
        loop.server.close()  # the Map Manager exits: it is stopped first at a run's end
        robot = loop.robots[0]
        robot.await_frame(0)  # no exception: the Stop is read from the barrier next
        assert robot._early is None
    finally:
        loop.close()
