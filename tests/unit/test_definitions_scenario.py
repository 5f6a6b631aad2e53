"""Scenario files: schema, defaults and presets, errors with YAML lines, random placement."""

from __future__ import annotations

import itertools
import json
import math
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rune_master.definitions import (
    DefinitionError,
    load_scenario,
    parse_scenario,
    scenario_json_schema,
)
from rune_master.definitions.random_layout import PlacementError, place_random
from rune_master.definitions.scenario_schema import RandomModel

MINIMAL = """\
environment:
  preset: indoor
robots:
  - id: rb01
    priority: 1
    source: [0, 0]
    destination: [10, 0]
"""


def problems_of(text: str) -> list[str]:
    with pytest.raises(DefinitionError) as info:
        parse_scenario(textwrap.dedent(text), "s.yaml")
    return [str(p) for p in info.value.problems]


def test_defaults_are_the_thesis_robot_parameters() -> None:
    s = parse_scenario(MINIMAL, "s.yaml")
    rb = s.robot("rb01")
    assert (rb.radius, rb.max_velocity, rb.source, rb.destination) == (1.0, 0.5, (0, 0), (10, 0))
    assert (s.sensors.visual_range, s.step_ms, s.step_s) == (10.0, 250, 0.25)
    assert (s.mode, s.on_arrival, s.planner.algorithm) == ("realtime", "leave", 1)
    assert s.obstacles == () and s.robot_ids == ("rb01",)


def test_presets_fill_table_6_1_and_fields_override_them() -> None:
    indoor = parse_scenario(MINIMAL).environment
    assert (indoor.alpha, indoor.sigma, indoor.radio.pt_dbm) == (5.6, 2.0, 15.0)
    outdoor = parse_scenario(MINIMAL.replace("indoor", "outdoor")).environment
    assert (outdoor.alpha, outdoor.sigma, outdoor.radio.pt_dbm) == (3.32, 2.0, 10.8)
    custom = parse_scenario(MINIMAL.replace("preset: indoor", textwrap.dedent("""\
        preset: outdoor
          sigma: 0.0
          radio: {pt_dbm: 18, standard: g, channel: 6, packet_size: 512, adapter: cisco_abg}""")))
    env = custom.environment
    assert (env.alpha, env.sigma, env.radio.pt_dbm, env.radio.standard) == (3.32, 0.0, 18, "g")
    plain = parse_scenario(MINIMAL.replace("preset: indoor", "alpha: 3.0")).environment
    assert (plain.preset, plain.alpha, plain.sigma, plain.radio.pt_dbm) == (None, 3.0, 0.0, 20.0)


def test_type_errors_name_the_field_path_and_its_line() -> None:
    text = MINIMAL + "  - id: rb02\n    priority: 2\n    source: [5, x]\n" \
                     "    destination: [1, 1]\n    radius: -1\n"
    assert problems_of(text) == [
        "s.yaml:10:17: robots[1].source[1]: Input should be a valid number, unable to parse "
        "string as a number",
        "s.yaml:12:13: robots[1].radius: Input should be greater than 0",
    ]


def test_missing_unknown_and_cross_field_errors() -> None:
    assert problems_of(MINIMAL.replace("    priority: 1\n", "")) == [
        "s.yaml:4:5: robots[0].priority: Field required"]
    assert problems_of(MINIMAL + "step: 100\n") == ["s.yaml:8:1: step: unknown field (misspelt?)"]
    assert problems_of(MINIMAL.replace("preset: indoor", "preset: underwater"))[0].startswith(
        "s.yaml:2:11: environment.preset: Input should be 'indoor' or 'outdoor'")
    assert problems_of(MINIMAL + "planner: {d_min: 6, D_max: 5}\n") == [
        "s.yaml:8:10: planner: d_min (6.0) must be below D_max (5.0)"]
    assert problems_of(MINIMAL + "planner:\n  setting: as-written\n") == [
        "s.yaml:9:12: planner.setting: Input should be 'project' or 'thesis'"]
    assert parse_scenario(MINIMAL + "planner: {setting: thesis}\n", "s.yaml").planner.setting \
        == "thesis"
    assert parse_scenario(MINIMAL, "s.yaml").planner.setting == "project"
    assert problems_of(MINIMAL.replace("preset: indoor", "radio: {adapter: orinoco, "
                                       "standard: g}")) == [
        "s.yaml:2:10: environment.radio: adapter orinoco supports 802.11b only, not 802.11g"]
    assert problems_of(MINIMAL.replace("preset: indoor", "sigma: 1")) == [
        "s.yaml:2:3: environment: give a preset (indoor or outdoor) or alpha (and sigma)"]


def test_obstacle_shape_discriminator_defaults_to_circle() -> None:
    ok = parse_scenario(MINIMAL + "obstacles:\n  - {id: o1, radius: 2, position: [5, 5]}\n"
                                  "  - {id: o2, shape: circle, radius: 1, position: [5, -5],\n"
                                  "     moving: {waypoints: [[0, -5]], speed: 0.2}}\n")
    o1, o2 = ok.obstacles
    assert (o1.shape.kind, o1.radius, o1.motion) == ("circle", 2.0, None)
    assert o2.motion is not None and o2.motion.waypoints == ((0, -5),) and o2.motion.loop
    assert problems_of(MINIMAL + "obstacles:\n  - {id: o1, shape: oval, position: [5, 5]}\n") == [
        "s.yaml:9:5: obstacles[0]: unknown obstacle shape; valid shapes: circle, box, polygon"]
    assert problems_of(MINIMAL + "obstacles:\n  - {id: o1, position: [5, 5]}\n") == [
        "s.yaml:9:5: obstacles[0].radius: Field required"]


def test_yaml_syntax_duplicate_keys_and_empty_files() -> None:
    assert problems_of("robots: [\n")[0].startswith("s.yaml:2:1: YAML:")
    assert problems_of(MINIMAL + "mode: fast\nmode: realtime\n") == [
        "s.yaml:9:1: duplicate key 'mode' (first at line 8)"]
    assert problems_of("# nothing\n") == [
        "s.yaml:1:1: empty scenario file: expected a mapping with environment and robots"]
    assert problems_of("[" * 3000) == ["s.yaml:1:65: YAML: nested deeper than 64 levels"]
    assert problems_of("[1, 2]\n")[0].startswith("s.yaml:1:1: Input should be a valid dictionary")


def test_resolve_checks_ids_priorities_and_clearance() -> None:
    text = MINIMAL + textwrap.indent(textwrap.dedent("""\
        - {id: rb01, priority: 1, source: [0.5, 0], destination: [3, 3]}
        """), "  ") + "obstacles:\n  - {id: o1, radius: 1, position: [10, 0.5]}\n"
    assert problems_of(text) == [
        "s.yaml:7:18: robots[0].destination: rb01's destination overlaps obstacle o1",
        "s.yaml:8:10: robots[1].id: duplicate id 'rb01' (already used by robots[0])",
        "s.yaml:8:26: robots[1].priority: priority 1 is also rb01's; priorities must differ",
        "s.yaml:8:37: robots[1].source: rb01 starts overlapping rb01",
    ]


def test_name_defaults_to_the_directory_or_file(tmp_path) -> None:
    (tmp_path / "exp7").mkdir()
    (tmp_path / "exp7" / "scenario.yaml").write_text(MINIMAL)
    (tmp_path / "other.yaml").write_text(MINIMAL + "name: given\n")
    (tmp_path / "third.yaml").write_text(MINIMAL)
    assert load_scenario(tmp_path / "exp7" / "scenario.yaml").name == "exp7"
    assert load_scenario(tmp_path / "other.yaml").name == "given"
    assert load_scenario(tmp_path / "third.yaml").name == "third"


def test_unreadable_file_is_a_positioned_error(tmp_path) -> None:
    with pytest.raises(DefinitionError, match=r"nope\.yaml:1:1: cannot read scenario file"):
        load_scenario(tmp_path / "nope.yaml")


def test_json_schema_is_published_and_serialisable() -> None:
    schema = scenario_json_schema()
    assert {"environment", "robots", "obstacles", "random", "on_arrival"} <= set(
        schema["properties"])
    assert schema["required"] == ["environment"]
    assert "circle" in json.dumps(schema)


# --- random placement ---------------------------------------------------------------------

SPEC = RandomModel(robots=60, obstacles=25, range=100.0, seed=1, margin=0.5, min_travel=20.0)


def _placed(spec: RandomModel = SPEC, seed: int = 1):
    return place_random(spec, np.random.default_rng(seed), robot_radius=1.0, max_velocity=0.5)


def test_placement_is_deterministic_in_its_seed() -> None:
    assert _placed() == _placed()
    assert _placed() != _placed(seed=2)


def test_placement_keeps_sources_destinations_and_obstacles_apart() -> None:
    robots, obstacles = _placed()
    assert len(robots) == 60 and len(obstacles) == 25
    half = SPEC.range / 2
    for a, b in itertools.combinations(robots, 2):
        assert math.dist(a.source, b.source) >= a.radius + b.radius + SPEC.margin
        assert math.dist(a.destination, b.destination) >= a.radius + b.radius + SPEC.margin
    for rb in robots:
        assert math.dist(rb.source, rb.destination) >= SPEC.min_travel
        for point in (rb.source, rb.destination):
            assert all(abs(c) <= half - rb.radius + 0.01 for c in point)
            for ob in obstacles:
                assert math.dist(point, ob.position) >= rb.radius + ob.radius + SPEC.margin
    for a, b in itertools.combinations(obstacles, 2):
        assert math.dist(a.position, b.position) >= a.radius + b.radius + SPEC.margin
    assert all(1.0 <= ob.radius <= 2.0 for ob in obstacles)
    assert [r.id for r in robots[:2]] == ["rb01", "rb02"] and robots[-1].priority == 60


def test_placement_fails_clearly_when_the_field_is_too_crowded() -> None:
    crowded = RandomModel(robots=200, range=10.0, seed=0)
    with pytest.raises(PlacementError, match="too crowded"):
        _placed(crowded)
    text = MINIMAL + "random: {robots: 200, range: 10, seed: 0}\n"
    assert problems_of(text)[0].startswith("s.yaml:8:9: random: robot rb")


def test_random_robots_join_fixed_ones_after_them() -> None:
    s = parse_scenario(MINIMAL + "random: {robots: 3, obstacles: 2, range: 60, seed: 7, "
                                 "robot_prefix: gen}\n")
    assert s.robot_ids == ("rb01", "gen01", "gen02", "gen03")
    assert [r.priority for r in s.robots] == [1, 2, 3, 4]
    assert [o.id for o in s.obstacles] == ["obs01", "obs02"]
    s = parse_scenario(MINIMAL + "random: {robots: 2, range: 60, seed: 7}\n")
    assert s.robot_ids == ("rb01", "rb02", "rb03")  # numbering skips the listed rb01
    assert all(math.dist(r.source, (0, 0)) >= 2.5 for r in s.robots[1:])


_yaml_pieces = st.sampled_from([
    "environment:", " preset: indoor", "robots:", "- id: rb01", "  priority: 1", "[", "]", "{",
    "}", ": ", "\n", "  ", "- ", "source: [0, 0]", "destination: [1, 1]", "random:", "range: 5",
    "robots: 3", "seed: 0", "obstacles:", "shape: box", "radius: -1", "&a", "*a", "!!str", "'",
    '"', "#", "mode: fast", "1e400", "null",
])


_VALID = MINIMAL + """obstacles:
  - {id: o1, radius: 1, position: [5, 5], moving: {waypoints: [[1, 1]], speed: 1}}
random: {robots: 2, obstacles: 1, range: 40, seed: 3}
planner: {algorithm: 2, K: 5}
"""


@st.composite
def _mutants(draw: st.DrawFn) -> str:
    """A valid scenario with a few characters deleted, replaced or inserted."""
    text = _VALID
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(text)))
        new = draw(st.sampled_from(["", "-", ":", " ", "\n", "[", "]", "{", "x", "0", "-1"]))
        text = text[:i] + new + text[i + draw(st.integers(0, 3)):]
    return text


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.text(max_size=60), st.lists(_yaml_pieces, max_size=30).map("".join),
                 _mutants()))
def test_any_text_gives_a_scenario_or_positioned_errors(text: str) -> None:
    try:
        scenario = parse_scenario(text, "fuzz.yaml")
    except DefinitionError as exc:
        for p in exc.problems:
            assert p.where.file == "fuzz.yaml" and p.where.line >= 1 and p.where.col >= 1
    else:
        assert scenario.robots
