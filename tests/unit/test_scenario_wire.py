"""The scenario as the spaces get it: the master's resolved model, through JSON, unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rune_master.definitions import load_scenario
from runespace.scenario import Box, Circle, Polygon, Scenario

SHIPPED = sorted(Path(__file__).resolve().parents[2].glob("scenarios/*/scenario.yaml"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.parent.name)
def test_every_shipped_scenario_survives_the_wire(path: Path) -> None:
    resolved = load_scenario(path)
    wire = json.loads(json.dumps(resolved.to_json()))  # what SpaceConfig carries
    decoded = Scenario.from_json(wire)
    assert decoded == resolved
    assert decoded.to_json() == wire


def test_shapes_and_motion_come_back_as_their_own_types() -> None:
    office = Scenario.from_json(load_scenario(SHIPPED[0].parent.parent / "office/scenario.yaml")
                                .to_json())
    kinds = {type(o.shape) for o in office.obstacles}
    assert {Box, Polygon} <= kinds | {Circle}


def test_a_field_missing_on_the_wire_is_an_error_naming_it_not_a_default() -> None:
    wire = load_scenario(SHIPPED[0]).to_json()
    del wire["sensors"]["neighbour_timeout_s"]
    with pytest.raises(KeyError, match="neighbour_timeout_s"):
        Scenario.from_json(wire)
