"""Two robots that wait, each in the other's only way, do not wait for ever (the office's
deadlock): priority breaks the tie, and the lower-priority robot gives way.

The office in fast mode ended at its 400 s limit with rb04 and rb10 never arriving: rb04 had
stepped into S2's doorway and waited there, rb10 (the highest priority) wanted to go through
that doorway and waited in front of it, and each kept clear of the other for good, since a
robot that waits "cannot give way". Here the same two robots at the same places, with S2 and
the corridor round them, their real Agents and the real World (tests/support/lockstep.py).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from lockstep import Lockstep, by_expansions

from robot.agent import Agent
from robot.planner import PlannerParams, PlanResult
from robot.planner.evasion import STAND_CLEAR_S
from rune_master.definitions import parse_scenario
from runespace.messages import (
    HardwareFrame,
    MapManagerMessage,
    RobotApplicationMessage,
    Settings,
)
from runespace.scenario import Scenario

# S2 (x 10-20, y 0-10) and the corridor above it (y 10-16), closed at x 8 and 24: the doorway
# between them is x 13.5-16.5. Every wall is within the robots' visual range from the start.
DOORWAY = Scenario.from_json(parse_scenario("""
environment: {preset: indoor}
planner: {algorithm: 2}
time_limit_s: 120
on_arrival: leave
robots:
  - {id: rb04, priority: 4, source: [15.89, 8.96], destination: [22.5, 13.0]}   # in the doorway
  - {id: rb10, priority: 10, source: [15.23, 11.53], destination: [17.5, 2.5]}  # in front of it
obstacles:
  - {id: wall_s, shape: box, position: [15.0, 0.0], width: 10.2, height: 0.2}
  - {id: wall_w, shape: box, position: [10.0, 5.0], width: 0.2, height: 10.0}
  - {id: wall_e, shape: box, position: [20.0, 5.0], width: 0.2, height: 10.0}
  - {id: wall_cs1, shape: box, position: [10.75, 10.0], width: 5.5, height: 0.2}
  - {id: wall_cs2, shape: box, position: [20.25, 10.0], width: 7.5, height: 0.2}
  - {id: wall_n, shape: box, position: [16.0, 16.0], width: 16.2, height: 0.2}
  - {id: wall_cw, shape: box, position: [8.0, 13.0], width: 0.2, height: 6.2}
  - {id: wall_ce, shape: box, position: [24.0, 13.0], width: 0.2, height: 6.2}
""").to_json())


def _waits_at(rid: str, priority: int, xy: tuple[float, float]) -> RobotApplicationMessage:
    return RobotApplicationMessage(id=rid, priority=priority, radius=1.0,
                                   trajectory=[[0.0, *xy]], seq=0, step=0, waiting=True)


@pytest.mark.parametrize("setting", ["project", "thesis"])
def test_two_robots_waiting_in_each_others_way_both_arrive(setting):
    params = PlannerParams.of(dataclasses.replace(DOORWAY.planner, setting=setting))
    run = Lockstep(DOORWAY, params, by_expansions(400))
    # each has heard that the other waits where it stands (what the office's robots knew)
    run.agents["rb04"].application(_waits_at("rb10", 10, (15.23, 11.53)))
    run.agents["rb10"].application(_waits_at("rb04", 4, (15.89, 8.96)))
    run.run(until_s=100.0)
    assert run.world.arrived_ids() == ["rb04", "rb10"], {r: a.state for r, a in run.agents.items()}
    assert run.collisions == []


SETTINGS = Settings(id="rb10", radius=1.0, priority=10, source=(0, 0), destination=(20, 0),
                    max_velocity=0.5)


def _hopeless(problem, rng):
    _hopeless.problems.append(problem)
    return PlanResult(found=False, trajectory=None, arrival_time=None, plan_ms=1.0,
                      reason="no path found within the budget")


def _stands_until(problem, x: float) -> float | None:
    """Until when ``problem`` keeps clear of the robot standing at (x, 0); None: for good."""
    (disc,) = [m for m in problem.moving if m.trajectory.points[0].tolist() == [x, 0.0]]
    return disc.trajectory.end_time if disc.leaves_on_arrival else None


def test_a_waiting_robot_keeps_clear_of_lower_ones_that_wait_for_a_while_not_for_good():
    _hopeless.problems = []
    a = Agent(SETTINGS, PlannerParams(), np.random.default_rng(0), planner=_hopeless,
              retry_steps=4)
    a.hardware(HardwareFrame(step=0, t=0.0, gps=(0, 0), messages=[
        MapManagerMessage(type="detect_neighbourhood", node="robot", id="rb04", ip="10.1.0.3")]))
    a.application(_waits_at("rb04", 4, (8.0, 0.0)))
    a.update(0, 0.0, (0, 0))  # not waiting yet: rb04 is kept clear of for good
    assert _stands_until(_hopeless.problems[-1], 8.0) is None and a.state == "waiting"
    a.update(4, 1.0, (0, 0))  # waiting itself: rb04 only until 1 s + STAND_CLEAR_S
    assert _stands_until(_hopeless.problems[-1], 8.0) == pytest.approx(1.0 + STAND_CLEAR_S)
    a.update(8, 2.0, (0, 0))  # the time holds while rb04 says nothing new
    assert _stands_until(_hopeless.problems[-1], 8.0) == pytest.approx(1.0 + STAND_CLEAR_S)
    # rb04 moved on and waits somewhere else: a new time, from the next attempt on
    a.application(_waits_at("rb04", 4, (8.0, 0.0)).model_copy(
        update={"seq": 1, "trajectory": [[2.0, 8.0, 0.0], [4.0, 8.0, 1.0]]}))
    a.update(12, 3.0, (0, 0))
    (disc,) = _hopeless.problems[-1].moving
    assert disc.trajectory.points[-1].tolist() == [8.0, 1.0]
    assert disc.leaves_on_arrival and disc.trajectory.end_time == pytest.approx(3.0 + STAND_CLEAR_S)
