"""Bodies of any shape (runespace.shapes): validation, convex parts, FCL against independent
geometry, scenario-file errors with file/line/field, and the planner's shape checks."""

from __future__ import annotations

import math
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot.planner import CollisionWorld, Disc, PlannerParams, PlanningProblem, plan
from robot.planner.guide import Guide
from rune_master.definitions import DefinitionError, parse_scenario
from runespace import shapes
from runespace.messages import MapManagerMessage, ShapeMessage, encode
from runespace.shapes import Box, Circle, Polygon, Scene

# -- independent geometry (no runespace, no FCL) ----------------------------------------------


def inside(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd ray casting for points ``(k, 2)`` against any simple polygon."""
    x, y = p[:, 0:1], p[:, 1:2]
    a, b = poly, np.roll(poly, -1, axis=0)
    crosses = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xs = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return (np.sum(crosses & (x < xs), axis=1) % 2) == 1


def gap_to_polygon(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of points ``(k, 2)`` to a simple polygon's region (0 inside)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    ap = p[:, None, :] - a[None]
    s = np.clip(np.sum(ap * ab, axis=2) / np.sum(ab * ab, axis=1), 0, 1)
    edge = np.linalg.norm(ap - s[:, :, None] * ab[None], axis=2).min(axis=1)
    return np.where(inside(p, poly), 0.0, edge)


def star(rng: np.random.Generator, centre: np.ndarray, n: int, r_lo: float, r_hi: float,
         ) -> np.ndarray:
    """A random star-shaped (so simple, usually concave) polygon: vertices at increasing
    angles less than half a turn apart, at random distances from the centre."""
    angles = (np.arange(n) + rng.uniform(0, 0.4, n)) * 2 * np.pi / n
    radii = rng.uniform(r_lo, r_hi, n)
    return centre + np.column_stack([radii * np.cos(angles), radii * np.sin(angles)])


# -- validation -------------------------------------------------------------------------------


@pytest.mark.parametrize(("points", "why"), [
    (((0, 0), (1, 1)), "at least 3 vertices, got 2"),
    (((0, 0), (2, 2), (2, 0), (0, 2)), "self-intersecting: edge points[0]-points[1] meets edge "
                                       "points[2]-points[3]"),
    (((0, 0), (4, 0), (4, 4), (2, 0), (0, 4)), "self-intersecting"),  # a vertex on an edge
    (((0, 0), (0, 0), (1, 1)), "points[0] and points[1] coincide"),
    (((0, 0), (1, 0), (2, 0)), "all its vertices lie on one line"),
    (((0, 0), (2, 0), (1, 0), (1, 1)), "fold back"),
    (((0, 0), (1, 0), (float("nan"), 1)), "finite"),
])
def test_a_polygon_that_is_not_simple_says_why(points, why) -> None:
    assert why in (shapes.polygon_problem(points) or "")
    with pytest.raises(ValueError, match=r"\S"):
        Polygon(points)


def test_degenerate_boxes_and_circles_are_refused() -> None:
    with pytest.raises(ValueError, match="degenerate box: height"):
        Box(0, 0, 1, 0)
    with pytest.raises(ValueError, match="positive radius"):
        Circle(0, 0, -1)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(3, 14))
def test_convex_parts_of_a_concave_polygon_are_convex_and_cover_it_exactly(seed, n) -> None:
    rng = np.random.default_rng(seed)
    pts = star(rng, np.zeros(2), n, 0.5, 4.0)
    poly = Polygon(tuple(map(tuple, pts)))
    parts = shapes.convex_parts(poly)
    assert all(shapes.is_convex(p) for p in parts)
    assert sum(abs(shapes.signed_area(p)) for p in parts) == pytest.approx(
        abs(shapes.signed_area(pts)), rel=1e-9)
    probe = rng.uniform(-4.5, 4.5, (3000, 2))
    in_parts = np.zeros(len(probe), dtype=bool)
    for p in parts:
        in_parts |= shapes.convex_gap(probe, p) == 0.0
    clear = gap_to_polygon(probe, pts) > 1e-6  # away from the boundary both sides agree
    inner = inside(probe, pts) & (np.abs(gap_to_polygon(probe, np.roll(pts, 0, 0))) == 0)
    assert np.array_equal(in_parts[clear], inside(probe, pts)[clear])
    assert in_parts[inner].all()


def test_an_l_shape_splits_into_two_parts_and_a_convex_polygon_stays_whole() -> None:
    ell = Polygon(((0, 0), (4, 0), (4, 1), (1, 1), (1, 3), (0, 3)))
    assert not ell.convex and len(shapes.convex_parts(ell)) == 2
    assert ell.centre == pytest.approx(centroid_by_sampling(ell.corners()), abs=0.02)
    octagon = Polygon(tuple((math.cos(a), math.sin(a)) for a in np.arange(8) * math.pi / 4))
    assert octagon.convex and len(shapes.convex_parts(octagon)) == 1


def centroid_by_sampling(poly: np.ndarray) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    p = rng.uniform(lo, hi, (200_000, 2))
    m = p[inside(p, poly)].mean(axis=0)
    return (float(m[0]), float(m[1]))


# -- FCL against independent geometry ---------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_point_gap_through_fcl_and_numpy_agree_with_independent_geometry(seed) -> None:
    rng = np.random.default_rng(seed)
    box = Box(*rng.uniform(-3, 3, 2), *rng.uniform(0.2, 5, 2), rng.uniform(0, 360))
    poly = Polygon(tuple(map(tuple, star(rng, rng.uniform(-3, 3, 2), 7, 0.5, 3))))
    for shape in (box, poly):
        probe = rng.uniform(-9, 9, (25, 2))
        truth = gap_to_polygon(probe, shape.corners())
        fcl_gap = np.array([shapes.point_gap(shape, p) for p in probe])
        np_gap = np.min([shapes.convex_gap(probe, part) for part in shapes.convex_parts(shape)],
                        axis=0)
        assert fcl_gap == pytest.approx(truth, abs=1e-6)
        assert np_gap == pytest.approx(truth, abs=1e-9)


def test_scene_broad_phase_finds_exactly_the_touching_pairs() -> None:
    rng = np.random.default_rng(3)
    bodies = [Box(*rng.uniform(0, 40, 2), *rng.uniform(0.5, 6, 2), rng.uniform(0, 180))
              for _ in range(15)]
    bodies += [Polygon(tuple(map(tuple, star(rng, rng.uniform(0, 40, 2), 6, 0.5, 3))))
               for _ in range(15)]
    static = Scene([(j, p) for j, b in enumerate(bodies) for p in shapes.fcl_parts(b)])
    a, r = rng.uniform(0, 40, (60, 2)), 0.7
    b = a + rng.uniform(-8, 8, (60, 2))
    movers = Scene([(100 + i, shapes.swept_disc(a[i], b[i], r)) for i in range(60)])
    found = movers.touching(static)
    s = np.linspace(0, 1, 801)[:, None]
    expected, unsure = set(), set()
    for i in range(60):
        path = a[i] + s * (b[i] - a[i])
        for j, body in enumerate(bodies):
            gap = float(gap_to_polygon(path, body.corners()).min())
            if abs(gap - r) < 0.03:
                unsure.add((100 + i, j))
            elif gap < r:
                expected.add((100 + i, j))
    assert expected and found - unsure == expected
    assert movers.queries >= len(found) + 1  # one broad-phase query, a narrow one per pair


# -- scenario files ---------------------------------------------------------------------------

MINIMAL = """\
environment:
  preset: indoor
robots:
  - {id: rb01, priority: 1, source: [0, 0], destination: [10, 0]}
obstacles:
"""


def problems_of(text: str) -> list[str]:
    with pytest.raises(DefinitionError) as info:
        parse_scenario(textwrap.dedent(text), "office.yaml")
    return [str(p) for p in info.value.problems]


def test_shape_errors_name_the_file_line_and_field() -> None:
    text = MINIMAL + (
        "  - {id: desk, shape: box, position: [5, 5], width: 2, height: 0}\n"
        "  - id: bowtie\n"
        "    shape: polygon\n"
        "    points: [[0, 3], [2, 5], [2, 3], [0, 5]]\n"
        "  - {id: sliver, shape: polygon, points: [[0, 3], [2, 5]]}\n"
        "  - {id: cart, shape: box, position: [9, 9], width: 1, height: 1,\n"
        "     moving: {waypoints: [[1, 1]], speed: 1}}\n"
    )
    assert problems_of(text) == [
        "office.yaml:6:64: obstacles[0].height: degenerate box: height must be greater than 0, "
        "not 0",
        "office.yaml:9:13: obstacles[1].points: self-intersecting: edge points[0]-points[1] "
        "meets edge points[2]-points[3]",
        "office.yaml:10:42: obstacles[2].points: a polygon needs at least 3 vertices, got 2",
        "office.yaml:12:14: obstacles[3].moving: boxes and polygons are static: only circle "
        "obstacles can move",
    ]


def test_sources_are_checked_against_the_nearest_point_of_a_shape_not_its_centre() -> None:
    wall = "  - {id: wall, shape: box, position: [5, 20], width: 40, height: 0.2}\n"
    # 10 m from the wall's centre, well inside its 20 m bounding circle, 9.9 m from the wall:
    clear = MINIMAL.replace("destination: [10, 0]", "destination: [5, 10]") + wall
    assert parse_scenario(clear, "s.yaml").obstacles[0].radius == pytest.approx(
        math.hypot(40, 0.2) / 2)
    # 15 m from its centre but 0.4 m from its edge:
    near = MINIMAL.replace("destination: [10, 0]", "destination: [-10, 19.5]") + wall
    assert problems_of(near) == [
        "office.yaml:4:58: robots[0].destination: rb01's destination overlaps obstacle wall"]


def test_resolved_shapes_keep_their_geometry() -> None:
    s = parse_scenario(MINIMAL + (
        "  - {id: desk, shape: box, position: [5, 5], width: 2, height: 1, angle_deg: 30}\n"
        "  - {id: ell, shape: polygon, points: [[0, 3], [4, 3], [4, 4], [1, 4], [1, 6], [0, 6]]}\n"
    ), "s.yaml")
    desk, ell = s.obstacles
    assert (desk.shape.kind, desk.shape.width, desk.shape.angle_deg) == ("box", 2.0, 30.0)
    assert ell.shape.kind == "polygon" and ell.position == pytest.approx(ell.shape.centroid)
    assert isinstance(ell.geometry(), Polygon) and not ell.geometry().convex


# -- messages ---------------------------------------------------------------------------------


def test_a_detect_obstacle_message_carries_a_shape_and_refuses_a_broken_one() -> None:
    m = MapManagerMessage(type="detect_obstacle", node="obstacle", id="desk", radius=1.2,
                          trajectory=[(0.0, 5.0, 5.0)],
                          shape=ShapeMessage(kind="box", width=2, height=1, angle_deg=30))
    back = MapManagerMessage.model_validate_json(encode(m))
    assert back.shape is not None and back.shape.kind == "box"
    body = shapes.shape_from_json((5.0, 5.0), back.shape.model_dump())
    assert body == Box(5.0, 5.0, 2.0, 1.0, 30.0)
    with pytest.raises(ValueError, match="self-intersecting"):
        ShapeMessage(kind="polygon", points=[(0, 0), (2, 2), (2, 0), (0, 2)])
    with pytest.raises(ValueError, match="width and height"):
        ShapeMessage(kind="box", width=2)


# -- the planner ------------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_closed_form_discs_and_fcl_circles_give_the_same_answers(seed) -> None:
    rng = np.random.default_rng(seed)
    centres, radii = rng.uniform(-10, 10, (6, 2)), rng.uniform(0.3, 3, 6)
    discs = [Disc(*c, r) for c, r in zip(centres, radii, strict=True)]
    circles = [Circle(*c, r) for c, r in zip(centres, radii, strict=True)]
    closed = CollisionWorld(radius=0.8, static=discs, margin=0.0)
    through_fcl = CollisionWorld(radius=0.8, shapes=circles, margin=0.0)
    p0, p1 = rng.uniform(-12, 12, (200, 2)), rng.uniform(-12, 12, (200, 2))
    a, b = closed.static_edges_free(p0, p1), through_fcl.static_edges_free(p0, p1)
    s = np.linspace(0, 1, 801)[:, None, None]
    path = p0[None] + s * (p1 - p0)[None]  # (samples, edges, 2)
    gap = (np.linalg.norm(path[:, :, None, :] - centres[None, None], axis=3)
           - radii[None, None]).min(axis=(0, 2)) - 0.8
    sure = np.abs(gap) > 0.05
    assert np.array_equal(a[sure], b[sure]) and np.array_equal(a[sure], gap[sure] > 0)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_concave_polygon_link_checks_agree_with_sampled_geometry(seed) -> None:
    rng = np.random.default_rng(seed)
    pts = star(rng, np.zeros(2), 9, 0.8, 5.0)
    world = CollisionWorld(radius=0.6, shapes=[Polygon(tuple(map(tuple, pts)))], margin=0.0)
    p0, p1 = rng.uniform(-8, 8, (40, 2)), rng.uniform(-8, 8, (40, 2))
    free = world.static_edges_free(p0, p1)
    s = np.linspace(0, 1, 801)[:, None]
    path = (p0[:, None, :] + s[None] * (p1 - p0)[:, None, :]).reshape(-1, 2)
    gap = gap_to_polygon(path, pts).reshape(40, -1).min(axis=1)
    sure = np.abs(gap - 0.6) > 0.05
    assert np.array_equal(free[sure], gap[sure] > 0.6)


def office_walls(door: float) -> list[Box]:
    """Two rooms side by side, joined only by a doorway ``door`` wide in the wall x = 0."""
    half = door / 2
    return [Box(0, (10 + half) / 2, 0.2, 10 - half), Box(0, -(10 + half) / 2, 0.2, 10 - half),
            Box(-10, 0, 0.2, 20), Box(10, 0, 0.2, 20), Box(0, 10, 20.2, 0.2),
            Box(0, -10, 20.2, 0.2)]


def test_the_guide_leads_through_the_doorway() -> None:
    walls = office_walls(2.4)
    guide = Guide(1.0, (), walls, np.array([-6.0, 7.0]), np.array([6.0, -7.0]))
    p, path = np.array([-6.0, 7.0]), []
    for _ in range(40):
        p = guide.aim(p[None])[0]
        path.append(p)
    path = np.array(path)
    assert np.linalg.norm(path[-1] - [6.0, -7.0]) < 0.5
    crossing = path[np.argmin(np.abs(path[:, 0]))]
    assert abs(crossing[1]) < 1.2  # through the doorway, not through the wall
    assert guide.distance(np.array([[-6.0, 7.0]]))[0] > math.dist((-6, 7), (6, -7))


def test_a_robot_plans_through_a_narrow_doorway_it_barely_fits() -> None:
    walls = office_walls(2.4)  # 0.2 m to spare either side of a 2 m robot
    problem = PlanningProblem(source=(-6.0, 7.0), destination=(6.0, -7.0), radius=1.0,
                              vmax=0.5, shapes=tuple(walls), hold_after_arrival=0.0,
                              params=PlannerParams(t=0.25, max_expansions=4000))
    found = sum(plan(problem, np.random.default_rng(seed)).found for seed in range(5))
    assert found == 5


# -- plots ------------------------------------------------------------------------------------


def test_the_trajectory_plot_draws_every_shape_to_scale() -> None:
    import matplotlib.pyplot as plt

    from rune_master.results.plots import _draw_obstacles

    obstacles = [
        {"id": "pillar", "shape": {"kind": "circle", "radius": 0.5}, "position": [1, 2]},
        {"id": "desk", "shape": {"kind": "box", "width": 2.0, "height": 1.0, "angle_deg": 30.0},
         "position": [5, 5]},
        {"id": "ell", "shape": {"kind": "polygon", "points": [[0, 3], [4, 3], [4, 4], [1, 4],
                                                             [1, 6], [0, 6]]},
         "position": [1.5, 4.0]},
    ]
    fig, ax = plt.subplots()
    _draw_obstacles(ax, obstacles)
    circle, desk, ell = ax.patches
    assert circle.radius == 0.5 and tuple(circle.center) == (1, 2)
    assert np.allclose(desk.get_xy()[:4], Box(5, 5, 2, 1, 30).corners())
    assert np.allclose(ell.get_xy()[:6], obstacles[2]["shape"]["points"])
    plt.close(fig)


# -- the robot --------------------------------------------------------------------------------


def test_a_robot_told_of_a_wall_in_its_way_replans_around_its_ends() -> None:
    from robot.agent import Agent
    from runespace.messages import HardwareFrame, Settings

    me = Settings(id="rb01", radius=1.0, priority=1, source=(0, 0), destination=(20, 0),
                  max_velocity=0.5)
    a = Agent(me, PlannerParams(t=0.2), np.random.default_rng(0))
    a.update(0, 0.0, (0.0, 0.0))
    assert len(a.trajectory) == 2  # straight: it knows nothing yet
    wall = MapManagerMessage(type="detect_obstacle", node="obstacle", id="wall", radius=4.01,
                             trajectory=[(0.25, 10.0, 0.0)],
                             shape=ShapeMessage(kind="box", width=0.2, height=8.0))
    a.hardware(HardwareFrame(step=1, t=0.25, gps=(0.1, 0.0), messages=[wall]))
    outcome = a.update(1, 0.25, (0.125, 0.0))
    assert outcome.planned and outcome.found
    w = a.trajectory.waypoints
    s = np.linspace(0, 1, 400)[:, None]
    path = np.vstack([p + s * (q - p) for p, q in zip(w[:-1, 1:], w[1:, 1:], strict=True)])
    gap = gap_to_polygon(path, Box(10.0, 0.0, 0.2, 8.0).corners())
    assert gap.min() >= 1.0 - 1e-6  # round one end of the wall, never through it
    assert np.abs(path[:, 1]).max() > 4.0
