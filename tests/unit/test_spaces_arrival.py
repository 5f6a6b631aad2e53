"""A robot that leaves on arrival is gone from the instant it reaches its destination, in the
robots' plans and in the Map Manager's ground truth alike.

Scenario 4's grazes (1.94-1.997 m apart for a reach of 2 m, in 10 of 60 runs, at the same
places whatever the seed): a higher-priority robot reached its destination inside a step
(rb25 at 77.58 s), its neighbours planned round it as gone from then on (its trajectory
``leaves``), and a lower-priority robot crossed the spot it docked at before the step ended
(77.75 s), while the Map Manager still held the docked robot there. Here the same thing with two
robots, their real Agents and the real World, step by step as the spaces run them.
"""

from __future__ import annotations

import numpy as np
import pytest

from mapmanager.world import Obstacles, World
from robot.agent import Agent
from robot.planner import MovingDisc, PlannerParams, trajectory_collides
from runespace.messages import (
    HardwareFrame,
    MapManagerMessage,
    RobotApplicationMessage,
    Settings,
)

STEP_S = 0.25
# rb02 (higher priority) goes east and docks at (10.005, 0) at 20.01 s, 0.01 s into a step;
# rb01 goes north across that spot, 2.005 m from it at 20.01 s and 1.885 m at the step's end.
DOCK = (10.005, 0.0)
RB02 = Settings(id="rb02", radius=1.0, priority=2, source=(0.0, 0.0), destination=DOCK,
                max_velocity=0.5)
RB01 = Settings(id="rb01", radius=1.0, priority=1, source=(10.005, -12.01),
                destination=(10.005, 12.0), max_velocity=0.5)
ARRIVAL_S = 20.01


def _world(robots: list[Settings], leave: bool = True) -> World:
    none = Obstacles(ids=[], radius=np.zeros(0), start=np.zeros((0, 2)))
    return World(ids=[r.id for r in robots], position=np.array([r.source for r in robots]),
                 destination=np.array([r.destination for r in robots]),
                 vmax=np.array([r.max_velocity for r in robots]),
                 radius=np.array([r.radius for r in robots]), obstacles=none,
                 leave_on_arrival=leave)


def _message(agent: Agent, step: int) -> RobotApplicationMessage:
    """What the robot's space sends its neighbours (robot.space.RobotSpace._send)."""
    s = agent.settings
    assert agent.trajectory is not None
    return RobotApplicationMessage(id=s.id, priority=s.priority, radius=s.radius,
                                   trajectory=agent.trajectory.to_list(), seq=step, step=step,
                                   leaves=agent.leaves_at_end, waiting=agent.retry_at is not None)


@pytest.mark.parametrize("params", [PlannerParams(), PlannerParams.thesis()],
                         ids=["project", "thesis"])
def test_a_lower_priority_robot_crosses_where_a_robot_docked_in_the_same_step(params):
    robots = [RB01, RB02]
    world = _world(robots)
    agents = {s.id: Agent(s, params, np.random.default_rng(1)) for s in robots}
    heard: dict[str, list[RobotApplicationMessage]] = {s.id: [] for s in robots}
    news: dict[str, list[MapManagerMessage]] = {
        s.id: [MapManagerMessage(type="detect_neighbourhood", node="robot", id=o.id,
                                 ip="10.0.0.9") for o in robots if o is not s]
        for s in robots}
    for k in range(200):
        t = k * STEP_S
        sent: dict[str, list[RobotApplicationMessage]] = {s.id: [] for s in robots}
        for i, s in enumerate(robots):
            a = agents[s.id]
            if not world.present[i]:
                continue
            a.hardware(HardwareFrame(step=k, t=t, gps=tuple(world.position[i]),
                                     messages=news[s.id]))
            for m in heard[s.id]:  # what the neighbour sent last step
                a.application(m)
            outcome = a.update(k, t, tuple(world.position[i]))
            if outcome.changed:
                world.set_trajectory(i, a.trajectory.waypoints)
                for o in robots:
                    if o is not s:
                        sent[o.id].append(_message(a, k))
        heard = sent
        _, arrivals = world.advance(t, t + STEP_S)
        news = {s.id: [] for s in robots}
        for i in arrivals:
            news[world.ids[i]].append(MapManagerMessage(type="management", node="robot",
                                                        id=world.ids[i], event="arrived"))
        if world.arrived.all():
            break
    low, high = agents["rb01"], agents["rb02"]
    assert high.trajectory.end_time == pytest.approx(ARRIVAL_S)
    # rb01 knew rb02's plan, and its own is clear of it as rb02 said it would be: gone at 20.01
    assert "rb02" in low.robots and low.robots["rb02"].leaves
    assert not trajectory_collides(low.trajectory, [], [MovingDisc(1.0, high.trajectory,
                                                                   leaves_on_arrival=True)], 1.0)
    # ... and it is inside rb02's reach of the dock before that step ends: the case in point
    step_end = np.ceil(ARRIVAL_S / STEP_S) * STEP_S
    assert np.hypot(*(low.trajectory.position_at(step_end) - DOCK)) < 2.0
    assert world.arrived.all() and world.collisions == 0


def _two_robots_one_docking(second_from: tuple[float, float], second_to: tuple[float, float],
                            leave: bool = True) -> World:
    w = _world([RB02, Settings(id="rb01", radius=1.0, priority=1, source=second_from,
                               destination=second_to, max_velocity=0.5)], leave=leave)
    w.set_trajectory(0, np.array([[0.0, 0.0, 0.0], [ARRIVAL_S, *DOCK]]))
    return w


def _run(w: World, second: np.ndarray) -> list[tuple[float, str, str]]:
    w.set_trajectory(1, second)
    out = []
    for k in range(int(40 / STEP_S)):
        collisions, _ = w.advance(k * STEP_S, (k + 1) * STEP_S)
        out += [(k * STEP_S, c.a, c.b) for c in collisions]
    return out


def test_the_world_lets_a_docked_robot_go_at_its_arrival_instant_not_at_the_steps_end():
    crossing = np.array([[0.0, 10.005, -12.01], [48.02, 10.005, 12.0]])  # rb01's straight line
    assert _run(_two_robots_one_docking((10.005, -12.01), (10.005, 12.0)), crossing) == []


def test_what_touches_a_robot_before_it_docks_in_that_step_still_collides():
    # rb01 stands 2.003 m east of where rb02 is at 20.0 s: they touch at 20.006 s, before the dock
    standing = np.array([[0.0, 12.003, 0.0]])
    w = _two_robots_one_docking((12.003, 0.0), (30.0, 0.0))
    assert [(round(t, 2), {a, b}) for t, a, b in _run(w, standing)] == [(20.0, {"rb01", "rb02"})]


def test_a_robot_that_stays_on_arrival_stays_in_the_way():
    crossing = np.array([[0.0, 10.005, -12.01], [48.02, 10.005, 12.0]])
    w = _two_robots_one_docking((10.005, -12.01), (10.005, 12.0), leave=False)
    assert len(_run(w, crossing)) == 1
