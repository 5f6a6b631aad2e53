"""The scenarios shipped in scenarios/: valid, and as the thesis' Tables 6.3-6.7 give them."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import pytest

from rune_master.definitions import load_experiment, load_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"

# name → (robots, obstacles, environment preset, range of a random layout or None)
EXPECTED = {
    "scenario1": (1, 1, "indoor", None),
    "scenario2": (2, 0, "indoor", None),
    "scenario3": (10, 6, "indoor", None),
    "scenario3-alg2": (10, 6, "indoor", None),
    "scenario4": (50, 20, "outdoor", 100.0),
    "scenario4-55": (55, 20, "outdoor", 100.0),
    "scenario5": (100, 40, "outdoor", 200.0),
    "scenario5-110": (110, 40, "outdoor", 200.0),
    "scenario6-150": (150, 60, "outdoor", 245.0),
    "scenario6-200": (200, 80, "outdoor", 283.0),
    "scenario7-500": (500, 200, "outdoor", 447.2),
    "office": (10, 29, "indoor", None),
}

TABLE_6_6 = {  # id: (source, destination)
    "rb01": ((0, 30), (15, 0)), "rb02": ((15, 30), (0, 15)), "rb03": ((30, 30), (45, 0)),
    "rb04": ((0, 15), (30, 0)), "rb05": ((15, 15), (0, 30)), "rb06": ((30, 15), (0, 0)),
    "rb07": ((0, 0), (30, 15)), "rb08": ((15, 0), (30, 15)), "rb09": ((30, 0), (30, 30)),
    "rb10": ((45, 0), (15, 30)),
}
OBSTACLES_6_6 = [(10, 10), (10, 20), (20, 10), (20, 20), (40, 10), (40, 20)]


def _experiment(name: str):
    return load_experiment(SCENARIOS / name / "scenario.yaml", SCENARIOS / name / "experiment.rune")


def test_the_scaling_scenarios_keep_scenario_5s_density() -> None:
    def density(name: str) -> tuple[float, float]:
        robots, obstacles, _, side = EXPECTED[name]
        assert side is not None
        return robots / side**2 * 1e3, obstacles / side**2 * 1e3  # per 1,000 m²

    five = density("scenario5")
    for name in ("scenario6-150", "scenario6-200", "scenario7-500"):
        assert density(name) == pytest.approx(five, rel=0.01)
    assert load_scenario(SCENARIOS / "scenario7-500" / "scenario.yaml").mode == "fast"


#: Beyond the thesis (its Table 6.3 robots, its defaults): name → (robots, medium, routing).
BEYOND = {"manet-babel": (5, "per_receiver", "babel")}


#: Free-running spaces' examples (docs/spaces.md): name → (robots, of them free-running).
FREE = {"free-iperf3": (2, 2), "free-mqtt": (6, 4), "free-ros2": (3, 3)}


def test_every_scenario_directory_is_listed() -> None:
    shipped = {p.name for p in SCENARIOS.iterdir() if (p / "scenario.yaml").exists()}
    assert shipped == set(EXPECTED) | set(BEYOND) | set(FREE)


@pytest.mark.parametrize("name", sorted(FREE))
def test_the_free_running_examples_validate(name: str) -> None:
    robots, free = FREE[name]
    exp = _experiment(name)
    assert len(exp.scenario.robots) == robots and len(exp.scenario.free_ids) == free
    assert exp.scenario.mode == "realtime"  # a free-running space keeps real time
    assert {s.name for s in exp.definition.free_running} == set(exp.scenario.free_ids)
    assert all(s.image.split(":")[0] in ("free-tools", "ros2-tools")
               for s in exp.definition.free_running)


@pytest.mark.parametrize("name", sorted(BEYOND))
def test_the_network_scenarios_validate_with_their_network(name: str) -> None:
    robots, medium, routing = BEYOND[name]
    exp = _experiment(name)
    network = exp.scenario.network
    assert len(exp.scenario.robots) == robots
    assert (network.medium, network.routing) == (medium, routing)
    assert set(network.forwarding) == set(exp.scenario.robot_ids)
    assert network.flows and exp.scenario.mode == "realtime"


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_shipped_scenario_validates_with_the_thesis_counts(name: str) -> None:
    robots, obstacles, preset, _ = EXPECTED[name]
    exp = _experiment(name)
    s, d = exp.scenario, exp.definition
    assert (len(s.robots), len(s.obstacles), s.environment.preset) == (robots, obstacles, preset)
    assert len(d.robots) == robots and exp.map_manager.name == "map_manager"
    assert {sp.name for sp in d.robots} == set(s.robot_ids)
    for rb in s.robots:  # Table 6.3
        assert (rb.radius, rb.max_velocity) == (1.0, 0.5)
        assert d.linked(rb.id, "map_manager")
    assert (s.sensors.visual_range, s.step_ms, s.on_arrival) == (10.0, 250, "leave")
    assert len(set(r.priority for r in s.robots)) == robots


def test_scenario1_and_2_as_tables_6_4_and_6_5() -> None:
    s1 = load_scenario(SCENARIOS / "scenario1" / "scenario.yaml")
    (rb,), (ob,) = s1.robots, s1.obstacles
    assert (rb.id, rb.priority, rb.source, rb.destination) == ("rb01", 10, (-20, 20), (20, -20))
    assert (ob.id, ob.priority, ob.radius, ob.position) == ("obs01", 20, 1.0, (0, 0))
    s2 = load_scenario(SCENARIOS / "scenario2" / "scenario.yaml")
    a, b = s2.robots
    assert (a.source, a.destination, b.source, b.destination) == \
        ((-20, 20), (20, -20), (20, -20), (-20, 20))
    assert a.priority < b.priority  # section 6.2.1: rb01 has the lower priority


@pytest.mark.parametrize("name", ["scenario3", "scenario3-alg2"])
def test_scenario3_coordinate_by_coordinate(name: str) -> None:
    s = load_scenario(SCENARIOS / name / "scenario.yaml")
    assert {r.id: (r.source, r.destination) for r in s.robots} == TABLE_6_6
    assert [o.position for o in s.obstacles] == OBSTACLES_6_6
    assert all(o.radius == 1.0 for o in s.obstacles)
    ranked = sorted(s.robots, key=lambda r: r.priority)
    assert [r.id for r in ranked] == sorted(TABLE_6_6)  # the higher the id, the higher
    assert s.planner.algorithm == (2 if name.endswith("alg2") else 1)
    assert len(_experiment(name).definition.conduits) == 10 * 9 + 2 * 10


@pytest.mark.parametrize("name", ["scenario4", "scenario4-55", "scenario5", "scenario5-110",
                                  "scenario6-150", "scenario6-200", "scenario7-500"])
def test_large_scenarios_are_random_but_fixed_and_well_spread(name: str) -> None:
    _, _, _, side = EXPECTED[name]
    s = load_scenario(SCENARIOS / name / "scenario.yaml")
    assert s == load_scenario(SCENARIOS / name / "scenario.yaml")  # same seed, same layout
    assert all(1.0 <= o.radius <= 2.0 for o in s.obstacles)
    assert len({o.radius for o in s.obstacles}) > 1
    half = side / 2
    for a, b in itertools.combinations(s.robots, 2):
        assert math.dist(a.source, b.source) >= 2.0
        assert math.dist(a.destination, b.destination) >= 2.0
    for rb in s.robots:
        for p in (rb.source, rb.destination):
            assert max(abs(p[0]), abs(p[1])) <= half
            assert all(math.dist(p, o.position) >= 1.0 + o.radius for o in s.obstacles)
    n = len(s.robots)
    assert len(_experiment(name).definition.conduits) == n * (n - 1) + 2 * n


def test_shipped_json_schema_is_current() -> None:
    import json

    from rune_master.definitions import scenario_json_schema

    shipped = json.loads((SCENARIOS / "scenario.schema.json").read_text())
    assert shipped == scenario_json_schema(), "regenerate scenarios/scenario.schema.json"


def test_readme_example_is_a_valid_scenario(tmp_path: Path) -> None:
    text = (SCENARIOS / "README.md").read_text()
    example = text.split("```yaml\n", 1)[1].split("```", 1)[0]
    s = load_scenario_text(example)
    assert len(s.robots) == 102 and len(s.obstacles) == 44
    assert s.obstacles[1].motion is not None
    assert [o.shape.kind for o in s.obstacles[2:4]] == ["box", "polygon"]


def load_scenario_text(text: str):
    from rune_master.definitions import parse_scenario

    return parse_scenario(text, "README.md")


def test_office_has_walls_desks_a_concave_counter_a_pillar_and_one_narrow_doorway() -> None:
    from runespace import shapes

    s = load_scenario(SCENARIOS / "office" / "scenario.yaml")
    kinds = {o.id: o.shape.kind for o in s.obstacles}
    assert sum(k == "box" for k in kinds.values()) == 27
    assert (kinds["pillar"], kinds["counter_n1"]) == ("polygon", "polygon")
    assert not shapes.Polygon(s.obstacles[-2].shape.points).convex  # the L-shaped counter
    assert shapes.Polygon(s.obstacles[-1].shape.points).convex  # the octagonal pillar
    # N2's doorway: the gap between the two corridor-wall boxes either side of x = 15 is wider
    # than one robot and narrower than two.
    by_id = {o.id: o for o in s.obstacles}
    left, right = by_id["wall_cn2"], by_id["wall_cn3"]
    gap = (right.position[0] - right.shape.width / 2) - (left.position[0] + left.shape.width / 2)
    assert 2 * 1.0 < gap < 4 * 1.0
    rooms = {(r.source[1] > 13, r.destination[1] > 13) for r in s.robots}
    assert rooms == {(True, False), (False, True)}  # every robot crosses the corridor


def test_rune_plan_finds_every_office_robot_a_way_offline(capfd) -> None:
    from rune_master.cli import main

    # Budgeted in expansions, not CPU time, so the answer depends on the seed alone.
    assert main(["plan", str(SCENARIOS / "office"), "--expansions", "400"]) == 0
    out = capfd.readouterr().out.splitlines()  # the robot's planner runs as its own process
    assert len(out) == 11 and out[-1].startswith("plan: scenario=office robots=10 found=10 ")
    assert all("arrives at" in line for line in out[:-1])
