"""The Map Manager's ground truth with bodies of any shape: FCL's broad phase and narrow phase
against an independent sampled check, the closed form against FCL for discs, and the visual
sensor measuring to the nearest point of a wall."""

from __future__ import annotations

import numpy as np
import pytest
from test_shapes import gap_to_polygon, star

from mapmanager.world import Obstacles, World
from rune_master.definitions import parse_scenario
from runespace.scenario import Scenario
from runespace.shapes import Box, Polygon, bounding_circle


def scene(robots: list[tuple], bodies: list, circles: list[tuple] = (), *, exact: bool = True,
          visual_range: float = 10.0, motions: dict | None = None) -> World:
    """``robots``: (position, radius); ``bodies``: boxes and polygons; ``circles``: (centre, r)."""
    m = len(circles) + len(bodies)
    radius = [r for _, r in circles] + [bounding_circle(b)[1] for b in bodies]
    start = [c for c, _ in circles] + [b.centre for b in bodies]
    obs = Obstacles(ids=[f"o{j}" for j in range(m)], radius=np.array(radius, dtype=float),
                    start=np.array(start, dtype=float).reshape(-1, 2), motions=motions or {},
                    bodies={len(circles) + k: b for k, b in enumerate(bodies)})
    n = len(robots)
    return World(ids=[f"r{i}" for i in range(n)],
                 position=np.array([p for p, _ in robots], dtype=float),
                 destination=np.full((n, 2), 1e6), vmax=np.full(n, 1e3),
                 radius=np.array([r for _, r in robots], dtype=float), obstacles=obs,
                 visual_range=visual_range, exact_circles=exact)


def random_scene(rng: np.random.Generator, exact: bool = True):
    boxes = [Box(*rng.uniform(0, 30, 2), *rng.uniform(0.3, 8, 2), rng.uniform(0, 180))
             for _ in range(5)]
    polygons = [Polygon(tuple(map(tuple, star(rng, rng.uniform(0, 30, 2), int(rng.integers(3, 9)),
                                              0.5, 4)))) for _ in range(5)]
    circles = [(tuple(rng.uniform(0, 30, 2)), float(rng.uniform(0.3, 3))) for _ in range(5)]
    robots = [(tuple(rng.uniform(0, 30, 2)), float(rng.uniform(0.3, 1.5))) for _ in range(8)]
    ends = [np.asarray(p) + rng.uniform(-6, 6, 2) for p, _ in robots]
    world = scene(robots, boxes + polygons, circles, exact=exact)
    for i, end in enumerate(ends):
        world.set_trajectory(i, np.array([[0.0, *robots[i][0]], [1.0, *end]]))
    return world, robots, ends, boxes + polygons, circles


def sampled_contacts(robots, ends, bodies, circles, tol: float = 0.02):
    """Which (robot, body) pairs come closer than touching, by 2001 samples of the step; pairs
    within ``tol`` of touching are left out (sampling cannot tell them)."""
    s = np.linspace(0, 1, 2001)[:, None]
    paths = [np.asarray(p) + s * (end - np.asarray(p)) for (p, _), end in zip(robots, ends,
                                                                              strict=True)]
    hits, unsure = set(), set()
    n = len(robots)

    def judge(pair, gap):
        if abs(gap) < tol:
            unsure.add(pair)
        elif gap < 0:
            hits.add(pair)

    for i, (path, (_, r)) in enumerate(zip(paths, robots, strict=True)):
        for j, (c, rc) in enumerate(circles):
            judge((f"r{i}", f"o{j}"), float(np.min(np.hypot(*(path - c).T))) - r - rc)
        for k, body in enumerate(bodies):
            gap = float(gap_to_polygon(path, body.corners()).min()) - r
            judge((f"r{i}", f"o{len(circles) + k}"), gap)
        for i2 in range(i + 1, n):
            d = float(np.min(np.hypot(*(path - paths[i2]).T)))
            judge((f"r{i}", f"r{i2}"), d - r - robots[i2][1])
    return hits, unsure


@pytest.mark.parametrize("seed", range(40))
def test_collisions_agree_with_an_independent_sampled_check(seed: int) -> None:
    rng = np.random.default_rng(seed)
    world, robots, ends, bodies, circles = random_scene(rng)
    collisions, _ = world.advance(0.0, 1.0)
    found = {(c.a, c.b) for c in collisions}
    hits, unsure = sampled_contacts(robots, ends, bodies, circles)
    assert found - unsure == hits
    assert world.collisions == len(found)
    for c in collisions:  # a shape's record is centre-to-shape against the robot's radius
        assert c.distance < c.reach


def test_the_random_scenes_have_both_answers_for_every_kind_of_body() -> None:
    kinds = {"box": [0, 0], "polygon": [0, 0], "circle": [0, 0], "robot": [0, 0]}
    for seed in range(40):
        _, robots, ends, bodies, circles = random_scene(np.random.default_rng(seed))
        hits, _ = sampled_contacts(robots, ends, bodies, circles)
        for i in range(len(robots)):
            for j in range(len(circles) + len(bodies) + len(robots)):
                if j < len(circles):
                    kind, b = "circle", f"o{j}"
                elif j < len(circles) + len(bodies):
                    kind = "box" if isinstance(bodies[j - len(circles)], Box) else "polygon"
                    b = f"o{j}"
                else:
                    kind, b = "robot", f"r{j - len(circles) - len(bodies)}"
                kinds[kind][(f"r{i}", b) in hits] += 1
    assert all(miss > 0 and hit > 0 for miss, hit in kinds.values()), kinds


@pytest.mark.parametrize("seed", range(20))
def test_closed_form_discs_and_fcl_discs_give_the_same_collisions_and_sightings(seed) -> None:
    from mapmanager.world import ObstacleMotion

    runs = []
    for exact in (True, False):
        rng = np.random.default_rng(seed)
        world, *_ = random_scene(rng, exact=exact)
        world.obstacles.motions[0] = ObstacleMotion(world.obstacles.start[0],
                                                    np.array([[15.0, 15.0], [5.0, 25.0]]),
                                                    8.0, True)
        events = []
        for k in range(4):
            sightings = world.sense_obstacles(float(k))
            collisions, _ = world.advance(float(k), float(k + 1))
            events.append(({(s.robot, s.obstacle, round(s.gap, 6)) for s in sightings},
                           {(c.a, c.b) for c in collisions}))
            for i in range(len(world.ids)):
                x, y = world.position[i]
                world.set_trajectory(i, np.array([[k + 1.0, x, y], [k + 2.0, x + 2.0, y - 1.0]]))
        runs.append(events)
        assert world.fcl_queries["collide"] > 0
    assert runs[0] == runs[1]


def test_a_wall_is_seen_when_its_nearest_point_comes_within_range_not_its_centre() -> None:
    wall = Box(0.0, 20.0, 40.0, 0.2)  # a wall along y = 20, from x = -20 to 20
    for exact in (True, False):
        world = scene([((15.0, 0.0), 1.0)], [wall], exact=exact)
        world.set_trajectory(0, np.array([[0.0, 15.0, 0.0], [100.0, 15.0, 50.0]]))  # north
        seen = []
        for k in range(200):
            t = k * 0.25
            seen += [(t, s) for s in world.sense_obstacles(t)]
            world.advance(t, t + 0.25)
        (t, s), = seen
        # The robot is at y = t/2; the wall's near face is y = 19.9: it is in range from
        # y = 9.9 on, when the wall's centre is still 18.0 m away.
        assert 19.8 <= t < 19.8 + 0.25
        assert 10.0 - 0.125 < s.gap <= 10.0 + 1e-9
        assert s.distance == pytest.approx(np.hypot(15.0, 20.0 - t / 2)) and s.distance > 17


def test_a_concave_obstacle_is_seen_by_its_nearest_point_inside_its_notch() -> None:
    u = Polygon(((0, 0), (10, 0), (10, 10), (8, 10), (8, 2), (2, 2), (2, 10), (0, 10)))
    world = scene([((5.0, 14.0), 0.5)], [u], visual_range=4.0)
    assert world.sense_obstacles(0.0) == []  # 5 m from the arms' inner corners
    world.position[0] = (5.0, 12.5)  # 3.9 m from them, 8.4 m from the centroid (5, 4.1)
    (s,) = world.sense_obstacles(1.0)
    assert s.gap == pytest.approx(np.hypot(3.0, 2.5), abs=1e-6)
    assert s.distance == pytest.approx(12.5 - (500 - 48 * 6) / 52)


def test_a_robot_follows_its_trajectory_round_a_corner_within_a_step() -> None:
    """The chord between two step instants would clip the box's corner; the planned path,
    round the corner through a waypoint mid-step, does not, and that is where the robot goes."""
    box = Box(0.0, 0.0, 2.0, 2.0)  # corner at (1, 1); the path keeps 1.05 m off both faces
    plan = np.array([[0.0, -1.0, 2.05], [3.05, 2.05, 2.05], [6.1, 2.05, -1.0]])  # 1 m/s
    chord_gap = gap_to_polygon(np.array([[1.55, 1.55]]), box.corners())[0]
    assert chord_gap < 1.0  # the straight line from (1.05, 2.05) to (2.05, 1.05) would touch
    world = scene([((1.05, 2.05), 1.0)], [box])
    world.vmax[:] = 1.0
    world.set_trajectory(0, plan)
    collisions, _ = world.advance(2.05, 4.05)
    assert collisions == [] and world.position[0] == pytest.approx([2.05, 1.05])
    slow = scene([((1.05, 2.05), 1.0)], [box])
    slow.vmax[:] = 0.8  # the 1.41 m chord fits in the 2 s step, the 2 m way round does not
    slow.set_trajectory(0, plan)
    collisions, _ = slow.advance(2.05, 4.05)
    assert [c.b for c in collisions] == ["o0"]


def test_world_reads_shapes_from_the_resolved_scenario() -> None:
    resolved = parse_scenario("""
environment: {preset: indoor}
robots: [{id: rb01, priority: 1, radius: 0.5, source: [0, 0], destination: [9, 9],
          max_velocity: 0.3}]
obstacles:
  - {id: desk, shape: box, position: [3, 3], width: 2.0, height: 1.0, angle_deg: 30.0}
  - {id: ell, shape: polygon, points: [[0, 3], [4, 3], [4, 4], [1, 4], [1, 6], [0, 6]]}
""")
    w = World.from_scenario(Scenario.from_json(resolved.to_json()))
    assert isinstance(w.obstacles.bodies[0], Box) and isinstance(w.obstacles.bodies[1], Polygon)
    assert w.obstacles.shape_json(0) == {"kind": "box", "width": 2.0, "height": 1.0,
                                         "angle_deg": 30.0}
    assert w.obstacles.radius[0] == pytest.approx(np.hypot(2.0, 1.0) / 2)
