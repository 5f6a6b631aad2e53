"""A robot's decisions (replan on collision with what it knows; wait and retry when no path) and
its loss accounting over a real loopback UDP socket."""

from __future__ import annotations

import select
import time

import numpy as np
import pytest

from robot import agent as agent_module
from robot.agent import Agent
from robot.planner import PlannerParams, PlanResult
from robot.planner.evasion import STAND_CLEAR_S
from runespace.messages import (
    HardwareFrame,
    MapManagerMessage,
    RobotApplicationMessage,
    Settings,
    encode,
)
from runespace.network import ApplicationSocket
from runespace.trajectory import Trajectory

SETTINGS = Settings(id="rb01", radius=1.0, priority=5, source=(0, 0), destination=(20, 0),
                    max_velocity=0.5)
PARAMS = PlannerParams(t=0.2)


def agent(**kw) -> Agent:
    return Agent(SETTINGS, PARAMS, np.random.default_rng(0), **kw)


def frame(step, *messages) -> HardwareFrame:
    return HardwareFrame(step=step, t=step * 0.25, gps=(0, 0), messages=list(messages))


def neighbour(rid="rb02", ip="10.1.0.3") -> MapManagerMessage:
    return MapManagerMessage(type="detect_neighbourhood", node="robot", id=rid, ip=ip)


def app(rid, priority, traj, seq=0) -> RobotApplicationMessage:
    return RobotApplicationMessage(id=rid, priority=priority, radius=1.0, trajectory=traj,
                                   seq=seq, step=0)


HEAD_ON = [[0.0, 20.0, 0.0], [40.0, 0.0, 0.0]]  # rb02 drives down our line toward us


def test_first_step_plans_then_moves_without_replanning():
    a = agent()
    first = a.update(0, 0.0, (0, 0))
    assert first.planned and first.changed and a.state == "planning"
    assert a.trajectory.points[-1].tolist() == [20.0, 0.0]
    again = a.update(1, 0.25, tuple(a.trajectory.position_at(0.25)))
    assert not again.planned and not again.changed and a.state == "moving"


def test_a_higher_priority_neighbour_on_our_path_makes_us_replan_around_it():
    a = agent()
    a.update(0, 0.0, (0, 0))
    assert a.hardware(frame(1, neighbour())) == ["rb02"]
    assert a.application(app("rb02", 9, HEAD_ON))
    out = a.update(1, 0.25, tuple(a.trajectory.position_at(0.25)))
    assert out.planned and out.found and out.changed
    assert not a.collides(0.25)


def test_a_lower_priority_robot_on_our_path_is_not_our_problem():
    a = agent()
    a.update(0, 0.0, (0, 0))
    a.hardware(frame(1, neighbour()))
    a.application(app("rb02", 1, HEAD_ON))
    assert not a.update(1, 0.25, tuple(a.trajectory.position_at(0.25))).planned


def test_what_a_gone_neighbour_said_is_forgotten_and_old_news_is_ignored():
    a = agent()
    a.hardware(frame(1, neighbour()))
    assert a.application(app("rb02", 9, HEAD_ON, seq=3))
    assert not a.application(app("rb02", 9, [[0.0, 5.0, 5.0]], seq=2))
    assert a.robots["rb02"].trajectory.points[0].tolist() == [20.0, 0.0]
    a.hardware(frame(2, MapManagerMessage(type="disappear_neighbourhood", node="robot",
                                          id="rb02")))
    assert a.neighbours == {} and a.robots == {}


def test_a_detected_obstacle_on_the_path_triggers_a_replan():
    a = agent()
    a.update(0, 0.0, (0, 0))
    a.hardware(frame(1, MapManagerMessage(type="detect_obstacle", node="obstacle", id="o",
                                          radius=1.0, trajectory=[[0.25, 10.0, 0.0]])))
    out = a.update(1, 0.25, tuple(a.trajectory.position_at(0.25)))
    assert out.planned and out.found and not a.collides(0.25)


def test_no_path_means_wait_in_place_and_retry_after_the_wait():
    calls = []

    def hopeless(problem, rng):
        calls.append(problem.t0)
        return PlanResult(found=False, trajectory=None, arrival_time=None, plan_ms=1.0,
                          reason="no path found within the budget")

    a = agent(planner=hopeless, retry_steps=4)
    out = a.update(0, 0.0, (0, 0))
    assert out.planned and not out.found and out.changed and a.state == "waiting"
    assert len(a.trajectory) == 1 and a.trajectory.points[0].tolist() == [0.0, 0.0]
    for k in (1, 2, 3):
        assert not a.update(k, k * 0.25, (0, 0)).planned and a.state == "waiting"
    again = a.update(4, 1.0, (0, 0))
    assert again.planned and not again.changed, "still standing at the same place"
    assert calls == [0.0, 1.0]


def _hopeless(problem, rng):
    return PlanResult(found=False, trajectory=None, arrival_time=None, plan_ms=1.0,
                      reason="no path found within the budget")


#: rb02 (higher priority) drives through (0, 0) at t = 6 s.
THROUGH = [[0.0, 3.0, 0.0], [66.0, -30.0, 0.0]]


def test_no_path_with_a_higher_priority_robot_coming_means_waiting_a_step_aside():
    a = agent(planner=_hopeless)
    a.hardware(frame(0, neighbour()))
    a.application(app("rb02", 9, THROUGH))
    out = a.update(0, 0.0, (0, 0))
    assert not out.found and out.changed and out.reason.endswith("; waits a step aside")
    assert a.state == "waiting" and len(a.trajectory) == 2
    assert not a.collides(0.0) and not a.stale
    rb02 = Trajectory(THROUGH)
    ts = np.arange(0.0, a.trajectory.end_time + STAND_CLEAR_S, 0.01)
    gaps = np.linalg.norm(a.trajectory.positions_at(ts) - rb02.positions_at(ts), axis=1)
    assert gaps.min() > 2.0


def test_a_waiting_robot_checks_news_against_the_time_it_stands_there():
    a = agent(planner=_hopeless, retry_steps=8)
    a.update(0, 0.0, (0, 0))
    assert a.state == "waiting" and len(a.trajectory) == 1
    a.hardware(frame(1, neighbour()))
    a.application(app("rb02", 9, THROUGH))  # there in 6 s, before the retry at 2 s + 4 s
    assert a.update(1, 0.25, (0, 0)).planned, "re-planned before the retry was due"


#: rb02 (lower priority) 2.6 m ahead, coming toward us along our line.
ONCOMING = [[0.0, 2.6, 0.0], [45.2, -20.0, 0.0]]


def _gap_until(ours: Trajectory, theirs: list, until: float) -> float:
    ts = np.arange(0.0, until, 0.01)
    return float(np.linalg.norm(ours.positions_at(ts) - Trajectory(theirs).positions_at(ts),
                                axis=1).min())


def test_a_new_plan_keeps_clear_of_lower_priorities_until_they_can_have_heard_of_it():
    a = agent()
    a.hardware(frame(0, neighbour()))
    a.application(app("rb02", 1, ONCOMING))
    assert a.update(0, 0.0, (0, 0)).found
    assert _gap_until(a.trajectory, ONCOMING, agent_module.REACTION_S) > 2.0


def test_without_the_reaction_time_that_plan_would_hit_the_lower_priority_robot(monkeypatch):
    monkeypatch.setattr(agent_module, "REACTION_S", 0.0)
    a = agent()
    a.hardware(frame(0, neighbour()))
    a.application(app("rb02", 1, ONCOMING))
    assert a.update(0, 0.0, (0, 0)).found
    assert _gap_until(a.trajectory, ONCOMING, 1.0) < 2.0, "the premise of the test above"


def test_only_lower_priorities_near_enough_to_be_hit_soon_are_planned_round():
    seen = []

    def capture(problem, rng):
        seen.append(problem.moving)
        return _hopeless(problem, rng)

    a = agent(planner=capture)
    a.hardware(frame(0, neighbour("rb02"), neighbour("rb03", "10.1.0.4"),
                     neighbour("rb04", "10.1.0.5"), neighbour("rb06", "10.1.0.6")))
    a.application(app("rb02", 1, ONCOMING))                # near: planned round for 1 s
    a.application(app("rb03", 2, [[0.0, 10.0, 5.0]]))     # far away
    a.application(app("rb04", 3, [[0.0, 1.5, 0.0]]))      # already touching us
    left = app("rb06", 4, [[-5.0, 5.0, 0.0], [-1.0, 2.5, 0.0]])
    a.application(left.model_copy(update={"leaves": True}))  # arrived there and left
    a.update(0, 0.0, (0, 0))
    (near,) = seen[0]
    assert near.leaves_on_arrival and near.trajectory.end_time == agent_module.REACTION_S
    assert near.trajectory.points[0].tolist() == [2.6, 0.0]


def test_a_lower_priority_robot_that_waits_on_our_path_is_kept_clear_of():
    a = agent()
    a.update(0, 0.0, (0, 0))
    a.hardware(frame(1, neighbour()))
    stuck = app("rb02", 1, [[0.25, 8.0, 0.0]]).model_copy(update={"waiting": True})
    assert a.application(stuck) and a.stale, "a robot that cannot give way is news"
    out = a.update(1, 0.25, tuple(a.trajectory.position_at(0.25)))
    assert out.planned and out.found
    ts = np.arange(0.25, a.trajectory.end_time + 5.0, 0.01)
    assert np.linalg.norm(a.trajectory.positions_at(ts) - [8.0, 0.0], axis=1).min() > 2.0
    moving_on = stuck.model_copy(update={"seq": 1, "waiting": False})  # it found a path
    assert a.application(moving_on) and not a.stale
    assert a.waiting_lower() == []


def test_arrival_ends_planning():
    a = agent()
    a.update(0, 0.0, (0, 0))
    a.hardware(frame(160, MapManagerMessage(type="management", node="robot", id="rb01",
                                            event="arrived")))
    assert not a.update(160, 40.0, (20, 0)).planned and a.state == "arrived"
    assert a.velocity(40.0, 0.25) == (0.0, 0.0)


def test_planner_params_come_from_the_scenarios_planner_section():
    from runespace.scenario import Planner

    p = PlannerParams.of(Planner(algorithm=1, k=12, d_min=0.4, d_max=6.0, l=9.0, t=0.1))
    assert (p.K, p.d_min, p.D_max, p.l, p.t, p.algorithm) == (12, 0.4, 6.0, 9.0, 0.1, 1)
    assert PlannerParams.of(Planner(1, 12, 0.4, 6.0, 9.0, 0.1), patience=None).patience is None


@pytest.fixture()
def sockets():
    logs: list[tuple] = []
    rx = ApplicationSocket("127.0.0.1", 0, lambda *a, **k: logs.append((a, k)))
    tx = ApplicationSocket("127.0.0.1", 0, lambda *a, **k: logs.append((a, k)))
    tx.port = rx.sock.getsockname()[1]
    yield tx, rx, logs
    tx.close()
    rx.close()


def _wait_drain(rx: ApplicationSocket, want: int, timeout_s: float = 10.0) -> list:
    """What ``rx`` received, once ``want`` messages came: woken by the socket, not a clock."""
    got: list = []
    deadline = time.monotonic() + timeout_s
    while len(got) < want:
        readable, _, _ = select.select([rx.sock], [], [], max(0.0, deadline - time.monotonic()))
        if not readable:
            raise AssertionError(f"{len(got)} of {want} messages came within {timeout_s:g} s: "
                                 f"{[m.seq for m in got]}")
        got += rx.drain()
    return got


def test_sequence_gaps_count_as_lost_and_late_ones_are_forgiven(sockets):
    tx, rx, _ = sockets
    msg = app("rb01", 5, [[0.0, 0.0, 0.0]])
    for seq in (0, 1, 4, 2, 5):  # 3 never comes; 2 comes late
        tx.sock.sendto(encode(msg.model_copy(update={"seq": seq})), ("127.0.0.1", tx.port))
    got = _wait_drain(rx, 5)
    assert [m.seq for m in got] == [0, 1, 4, 2, 5]
    c = rx.peers["rb01"]
    assert (c.received, c.lost, c.reordered, c.highest) == (5, 1, 1, 5)
    traffic = rx.take_traffic()
    assert traffic.received["rb01"] == 5 and traffic.lost["rb01"] == 1
    assert rx.take_traffic().received == {}


def test_sending_numbers_each_receiver_separately(sockets):
    tx, rx, _ = sockets
    msg = app("rb01", 5, [[0.0, 0.0, 0.0], [1.5, 2.25, 3.0]]).model_copy(update={"seq": 7})
    tx.next_seq["rb02"] = 9  # the splice must carry a number of more digits than the 0 it replaces
    for _ in range(3):
        tx.send({"rb02": "127.0.0.1"}, msg)
    tx.send({"rb03": "127.0.0.1", "rb04": "127.0.0.1"}, msg)
    got = _wait_drain(rx, 5)
    assert sorted(m.seq for m in got) == [0, 0, 9, 10, 11]
    # one encoding for all: every datagram is the message itself, but for its own seq
    assert all(m.model_copy(update={"seq": 7}) == msg for m in got)
    assert tx.take_traffic().sent == {"rb02": 3, "rb03": 1, "rb04": 1}


def test_garbage_datagrams_are_logged_and_dropped(sockets):
    tx, rx, logs = sockets
    good = encode(app("rb01", 5, [[0.0, 0.0, 0.0]]))
    for data in (b"\x00garbage", b'{"kind":"application"}', good):
        tx.sock.sendto(data, ("127.0.0.1", tx.port))
    got = _wait_drain(rx, 1)
    assert len(got) == 1 and rx.traffic.dropped == 2
    assert [a[0] for a, _ in logs] == ["dropped", "dropped"]
    assert all("reason" in k and "source" in k for _, k in logs)


def test_the_trajectory_is_checked_again_only_when_knowledge_changed():
    a = agent()
    a.update(0, 0.0, (0, 0))
    assert not a.stale
    a.hardware(frame(1, neighbour("rb02"), neighbour("rb03", "10.1.0.4")))
    assert a.stale
    a.update(1, 0.25, tuple(a.trajectory.position_at(0.25)))
    assert not a.stale
    a.application(app("rb02", 1, HEAD_ON))  # lower priority: not our problem
    assert not a.stale
    a.application(app("rb03", 9, [[0.0, 50.0, 50.0]]))  # higher priority: check again
    assert a.stale
    a.update(2, 0.5, tuple(a.trajectory.position_at(0.5)))
    assert not a.stale and a.state == "moving"


def test_only_what_is_new_is_checked_again_and_a_new_conflict_is_still_found(monkeypatch):
    checked: list[int] = []
    real = agent_module.trajectory_collides

    def counting(traj, static, moving, radius, **kw):
        checked.append(len(static) + len(moving) + len(kw.get("shapes", ())))
        return real(traj, static, moving, radius, **kw)

    monkeypatch.setattr(agent_module, "trajectory_collides", counting)
    a = agent()
    a.update(0, 0.0, (0, 0))
    far = [f"rb{i:02d}" for i in range(10, 40)]  # 30 higher-priority neighbours, far away
    a.hardware(frame(1, *(neighbour(r, f"10.1.0.{i}") for i, r in enumerate(far, 10))))
    for i, r in enumerate(far):
        a.application(app(r, 9, [[0.0, 100.0 + 3 * i, 100.0]]))
    assert not a.update(1, 0.25, tuple(a.trajectory.position_at(0.25))).planned
    assert checked == [30]
    a.hardware(frame(2, neighbour("rb02")))
    a.application(app("rb02", 9, HEAD_ON))  # one more, in the way
    assert a.update(2, 0.5, tuple(a.trajectory.position_at(0.5))).planned
    assert checked == [30, 1], "only the news was checked, and it was enough to replan"


def test_a_waiting_higher_priority_robot_is_an_obstacle_for_as_long_as_it_stands():
    a = agent()
    a.update(0, 0.0, (0, 0))
    a.hardware(frame(1, neighbour()))
    standing = RobotApplicationMessage(id="rb02", priority=9, radius=1.0, seq=0, step=0,
                                       trajectory=[[0.0, 10.0, 0.5]], leaves=False)
    assert a.application(standing)
    out = a.update(1, 0.25, tuple(a.trajectory.position_at(0.25)))
    assert out.planned and out.found and not a.collides(0.25)
    gone = standing.model_copy(update={"seq": 1, "leaves": True})  # it arrived there and left
    b = agent()
    b.update(0, 0.0, (0, 0))
    b.hardware(frame(1, neighbour()))
    b.application(gone)
    assert not b.update(1, 0.25, tuple(b.trajectory.position_at(0.25))).planned


def test_only_a_trajectory_ending_at_the_destination_leaves():
    a = agent()
    a.update(0, 0.0, (0, 0))
    assert a.leaves_at_end
    assert not agent(leave_on_arrival=False).leaves_at_end
    a.trajectory = Trajectory.stationary(1.0, 3.0, 0.0)
    assert not a.leaves_at_end
