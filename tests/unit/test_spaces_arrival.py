"""A robot that leaves on arrival is gone from the instant it reaches its destination, in the
robots' plans and in the Map Manager's ground truth alike.

Scenario 4's grazes (1.94-1.997 m apart for a reach of 2 m, in 10 of 60 runs, at the same
places whatever the seed): a higher-priority robot reached its destination inside a step
(rb25 at 77.58 s), its neighbours planned round it as gone from then on (its trajectory
``leaves``), and a lower-priority robot crossed the spot it docked at before the step ended
(77.75 s), while the Map Manager still held the docked robot there. Here the same thing with two
robots, their real Agents and the real World, step by step as the spaces run them
(tests/support/lockstep.py).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from lockstep import Lockstep, by_expansions

from mapmanager.world import Obstacles, World
from robot.planner import MovingDisc, PlannerParams, trajectory_collides
from rune_master.definitions import parse_scenario
from runespace.messages import Settings
from runespace.scenario import Scenario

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


TWO = Scenario.from_json(parse_scenario(f"""
environment: {{preset: indoor}}
planner: {{algorithm: 2}}
on_arrival: leave
robots:
  - {{id: rb01, priority: 1, source: {list(RB01.source)}, destination: {list(RB01.destination)}}}
  - {{id: rb02, priority: 2, source: {list(RB02.source)}, destination: {list(DOCK)}}}
""").to_json())


@pytest.mark.parametrize("setting", ["project", "thesis"])
def test_a_lower_priority_robot_crosses_where_a_robot_docked_in_the_same_step(setting):
    run = Lockstep(TWO, PlannerParams.of(dataclasses.replace(TWO.planner, setting=setting)),
                   by_expansions(400))
    run.run(until_s=ARRIVAL_S - STEP_S)
    low, high = run.agents["rb01"], run.agents["rb02"]
    assert high.trajectory.end_time == pytest.approx(ARRIVAL_S)
    # rb01 knows rb02's plan, and its own is clear of it as rb02 said it would be: gone at 20.01
    assert "rb02" in low.robots and low.robots["rb02"].leaves
    assert not trajectory_collides(low.trajectory, [], [MovingDisc(1.0, high.trajectory,
                                                                   leaves_on_arrival=True)], 1.0)
    # ... and it is inside rb02's reach of the dock before that step ends: the case in point
    step_end = np.ceil(ARRIVAL_S / STEP_S) * STEP_S
    assert np.hypot(*(low.trajectory.position_at(step_end) - DOCK)) < 2.0
    run.run(until_s=60.0)
    assert run.world.arrived.all() and run.collisions == []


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
