"""The Map Manager's world: motion along trajectories capped at vmax, sensing, neighbourhood,
collisions and arrivals (pure numpy, no sockets)."""

from __future__ import annotations

import numpy as np
import pytest

from mapmanager.world import Obstacles, World, closest_approach
from rune_master.definitions import parse_scenario
from runespace.motion import ObstacleMotion
from runespace.scenario import Scenario


def world(positions, destinations, *, obstacles=(), vmax=0.5, radius=1.0, leave=True,
          visual_range=10.0) -> World:
    n = len(positions)
    obs = Obstacles(ids=[f"o{j}" for j in range(len(obstacles))],
                    radius=np.array([r for _, r in obstacles], dtype=float),
                    start=np.array([p for p, _ in obstacles], dtype=float).reshape(-1, 2))
    return World(ids=[f"r{i}" for i in range(n)], position=np.array(positions, dtype=float),
                 destination=np.array(destinations, dtype=float), vmax=np.full(n, vmax),
                 radius=np.full(n, radius), obstacles=obs, visual_range=visual_range,
                 leave_on_arrival=leave)


def test_a_robot_without_a_trajectory_stands_still():
    w = world([(0, 0)], [(10, 0)])
    w.advance(0.0, 0.25)
    assert w.position.tolist() == [[0.0, 0.0]] and w.velocity.tolist() == [[0.0, 0.0]]


def test_a_robot_follows_its_trajectory_exactly_when_it_is_feasible():
    w = world([(0, 0)], [(4, 3)])
    w.set_trajectory(0, np.array([[0, 0, 0], [2, 1, 0], [4, 1, 0], [13, 4, 3]]))  # ≤ 0.5 m/s
    expected = {0.25: (0.125, 0), 1.0: (0.5, 0), 2.5: (1, 0), 4.5: (1 + 1 / 6, 1 / 6)}
    t = 0.0
    for t_next in np.arange(0.25, 13.01, 0.25):
        w.advance(t, float(t_next))
        t = float(t_next)
        if t in expected:
            assert w.position[0] == pytest.approx(expected[t])
    assert w.arrived.tolist() == [True]


def test_motion_is_capped_at_the_maximum_velocity():
    w = world([(0, 0)], [(100, 0)], vmax=0.5)
    w.set_trajectory(0, np.array([[0, 0, 0], [1, 10, 0]]))  # 10 m/s asked
    for k in range(8):
        w.advance(k * 0.25, (k + 1) * 0.25)
        assert np.linalg.norm(w.velocity[0]) <= 0.5 * (1 + 1e-9)
    assert w.position[0, 0] == pytest.approx(1.0)  # 2 s at 0.5 m/s


def test_trajectory_is_held_before_its_start_and_after_its_end():
    w = world([(0, 0)], [(50, 50)])
    w.set_trajectory(0, np.array([[5, 2, 0], [9, 4, 0]]))
    assert w.targets(1.0)[0].tolist() == [2.0, 0.0]
    assert w.targets(20.0)[0].tolist() == [4.0, 0.0]
    w.set_trajectory(0, np.array([[0, 1, 1]] + [[i, 1 + i * 0.1, 1] for i in range(1, 20)]))
    assert w.targets(10.0)[0] == pytest.approx([2.0, 1.0])  # longer trajectories fit too


def test_an_arrived_robot_leaves_the_field_or_stays():
    for leave in (True, False):
        w = world([(0, 0), (20, 20)], [(0.5, 0), (30, 20)], leave=leave)
        w.set_trajectory(0, np.array([[0, 0, 0], [1, 0.5, 0]]))
        for k in range(8):
            _, arrivals = w.advance(k * 0.25, (k + 1) * 0.25)
            if k == 3:
                assert arrivals == [0]
        assert w.arrived_ids() == ["r0"]
        assert ("r0" in w.present_positions()) is not leave


def test_obstacles_are_sensed_once_when_their_boundary_comes_within_range():
    w = world([(0, 0), (100, 100)], [(40, 0), (100, 0)], obstacles=[((20, 0), 2.0)])
    w.set_trajectory(0, np.array([[0, 0, 0], [80, 40, 0]]))
    seen_at = []
    for k in range(120):
        t = k * 0.25
        for s in w.sense_obstacles(t):
            seen_at.append((t, s.robot, s.gap))
        w.advance(t, t + 0.25)
    assert len(seen_at) == 1
    t, robot, gap = seen_at[0]
    assert robot == 0 and 10 - 0.125 < gap <= 10.0
    assert t == pytest.approx(16.0)  # x = 8: gap 20 - 8 - 2 = 10


def test_neighbourhood_appears_and_disappears_with_the_connected_pairs():
    w = world([(0, 0), (5, 0), (9, 0)], [(1, 1), (2, 2), (3, 3)])
    appeared, gone = w.neighbourhood([("r0", "r1"), ("r1", "r0"), ("r2", "r1")])
    assert sorted(appeared) == [(0, 1), (1, 0), (2, 1)] and gone == []
    appeared, gone = w.neighbourhood([("r0", "r1"), ("r1", "r0"), ("x", "r1")])
    assert appeared == [] and gone == [(2, 1)]
    appeared, gone = w.neighbourhood(None)
    assert sorted(gone) == [(0, 1), (1, 0)]


def test_a_neighbour_outlives_a_short_outage_and_disappears_after_the_timeout():
    w = world([(0, 0), (5, 0), (9, 0)], [(1, 1), (2, 2), (3, 3)])
    w.neighbour_timeout_steps = 3
    both = [("r0", "r1"), ("r1", "r0")]
    assert sorted(w.neighbourhood(both)[0]) == [(0, 1), (1, 0)]
    for _ in range(2):  # down for two steps: still neighbours
        assert w.neighbourhood([("r1", "r0")]) == ([], [])
    assert w.neighbourhood(both) == ([], [])  # up again: the count starts over
    assert w.neighbourhood([("r1", "r0")]) == ([], [])
    assert w.neighbourhood([("r1", "r0")]) == ([], [])
    assert w.neighbourhood([("r1", "r0")]) == ([], [(0, 1)])  # the third step down in a row
    assert w.neighbourhood([("r0", "r1"), ("r1", "r0")]) == ([(0, 1)], [])
    w.arrived[1] = True  # a robot that leaves the field is gone at once
    assert sorted(w.neighbourhood(both)[1]) == [(0, 1), (1, 0)]


def test_a_collision_is_counted_once_when_it_begins_even_between_step_instants():
    w = world([(-10, 0), (10, 0)], [(10, 0), (-10, 0)], vmax=100.0)
    w.set_trajectory(0, np.array([[0, -10, 0], [1, 10, 0]]))  # they pass through each other
    w.set_trajectory(1, np.array([[0, 10, 0], [1, -10, 0]]))
    collisions, _ = w.advance(0.0, 1.0)  # both ends far apart; the middle is not
    assert [(c.a, c.b) for c in collisions] == [("r0", "r1")]
    assert collisions[0].distance == pytest.approx(0.0) and w.collisions == 1


def test_robot_obstacle_contact_lasting_several_steps_is_one_collision():
    w = world([(0, 0)], [(10, 0)], obstacles=[((3, 0), 1.0)])
    w.set_trajectory(0, np.array([[0, 0, 0], [20, 10, 0]]))
    begun = []
    for k in range(40):
        collisions, _ = w.advance(k * 0.5, (k + 1) * 0.5)
        begun += [(k, c.b) for c in collisions]
    assert [b for _, b in begun] == ["o0"] and w.collisions == 1
    assert begun[0][0] == 4  # reach 2 m: x passes 1.0 in the fifth step (1.0 → 1.25)


def test_touching_exactly_is_not_a_collision():
    w = world([(0, 0), (2, 0)], [(0, 5), (2, 5)])
    collisions, _ = w.advance(0.0, 0.25)
    assert collisions == [] and w.collisions == 0


def test_closest_approach_matches_dense_sampling():
    rng = np.random.default_rng(7)
    a0, a1, b0, b1 = (rng.uniform(-5, 5, (6, 2)) for _ in range(4))
    exact = closest_approach(a0, a1, b0, b1)
    s = np.linspace(0, 1, 20001)[:, None, None]
    pa, pb = a0 + (a1 - a0) * s, b0 + (b1 - b0) * s
    sampled = np.linalg.norm(pa[:, :, None, :] - pb[:, None, :, :], axis=3).min(axis=0)
    assert np.all(exact <= sampled + 1e-12) and np.allclose(exact, sampled, atol=1e-3)


def test_a_looping_obstacle_moves_round_and_tells_its_future():
    m = ObstacleMotion(np.array([0.0, 0.0]), np.array([[4.0, 0.0], [4.0, 3.0]]), 1.0, True)
    assert m.period == pytest.approx(12.0)
    assert m.position_at(2.0).tolist() == [2.0, 0.0]
    assert m.position_at(14.0).tolist() == [2.0, 0.0]
    future = np.array(m.trajectory_from(2.0, 20.0))
    assert future[0].tolist() == [2.0, 2.0, 0.0] and future[-1, 0] > 22.0
    assert np.all(np.diff(future[:, 0]) > 0)
    once = ObstacleMotion(np.array([0.0, 0.0]), np.array([[4.0, 0.0]]), 2.0, False)
    assert once.position_at(100.0).tolist() == [4.0, 0.0]
    assert once.trajectory_from(0.0, 50.0) == [[0.0, 0.0, 0.0], [2.0, 4.0, 0.0]]


def test_world_reads_the_resolved_scenario_as_the_master_sends_it():
    resolved = parse_scenario("""
environment: {preset: indoor}
robots: [{id: rb01, priority: 1, radius: 0.5, source: [0, 0], destination: [5, 5],
          max_velocity: 0.3}]
obstacles: [{id: obs01, radius: 1.5, position: [3, 3],
             moving: {waypoints: [[3, 6]], speed: 0.5, loop: true}}]
sensors: {visual_range: 7.0, neighbour_timeout_s: 1.0}
step_ms: 300
on_arrival: stay
""")
    w = World.from_scenario(Scenario.from_json(resolved.to_json()))
    assert w.ids == ["rb01"] and w.radius.tolist() == [0.5] and w.visual_range == 7.0
    assert w.neighbour_timeout_steps == 4  # 1 s in steps of 0.3 s, rounded up
    assert not w.leave_on_arrival and w.obstacles.radius.tolist() == [1.5]
    assert w.obstacles.positions_at(2.0).tolist() == [[3.0, 4.0]]
