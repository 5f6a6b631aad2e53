"""Choosing what to capture: the scenario's ``capture:`` section and ``--capture`` (the API's
``capture``), resolved to robot ids as CONDUIT patterns are; bad input names FILE:LINE:COL."""

from __future__ import annotations

import pytest
from fakes import FakeRuntime
from rune_text import rune_definition

from rune_master.control.api_models import ExperimentCreate
from rune_master.control.inputs import InputRefused
from rune_master.control.testbed import Testbed
from rune_master.definitions import DefinitionError
from rune_master.definitions.scenario import parse_scenario

BASE = """\
name: t
environment: {preset: indoor}
robots:
  - {id: rb01, priority: 1, source: [0, 0], destination: [10, 0]}
  - {id: rb02, priority: 2, source: [0, 5], destination: [10, 5]}
  - {id: gs, priority: 3, source: [0, 10], destination: [10, 10]}
"""


def test_off_by_default_and_resolved_to_robot_ids() -> None:
    assert parse_scenario(BASE).capture is None
    capture = parse_scenario(BASE + "capture:\n  spaces: [gs, 'rb0[1-2]', 'rb*']\n"
                             "  taps: delivered\n  snaplen: 128\n").capture
    assert capture is not None
    assert (capture.spaces, capture.taps, capture.snaplen) == (("gs", "rb01", "rb02"),
                                                               ("delivered",), 128)


@pytest.mark.parametrize(("section", "where", "says"), [
    ("capture:\n  spaces: [rb01, nobody]\n", "s.yaml:8:18", "'nobody': not every robot"),
    ("capture:\n  spaces: ['x*']\n", "s.yaml:8:12", "names no robot"),
    ("capture:\n  spaces: [rb01]\n  snaplen: 20\n", "s.yaml:9:12", "greater than or equal"),
    ("capture:\n  spaces: []\n", "s.yaml:8:11", "at least 1"),
    ("capture:\n  spaces: [rb01]\n  taps: all\n", "s.yaml:9:9", "'both', 'sent'"),
])
def test_bad_input_names_file_line_column_and_field(section: str, where: str, says: str) -> None:
    with pytest.raises(DefinitionError) as err:
        parse_scenario(BASE + section, "s.yaml")
    assert where in str(err.value) and "capture." in str(err.value) and says in str(err.value)


def test_the_api_field_overrides_the_section_and_refuses_what_names_no_robot(tmp_path) -> None:
    testbed = Testbed(FakeRuntime(), "t", tmp_path)
    definition = rune_definition({"rb[01-02]": "local", "gs": "local"})
    run = testbed.create(ExperimentCreate(scenario_text=BASE + "capture:\n  spaces: [gs]\n",
                                          definition_text=definition, capture=["rb*"]))
    assert run.settings.capture is not None
    assert run.settings.capture.spaces == ("rb01", "rb02")
    assert run.settings.capture.taps == ("sent", "delivered")
    assert testbed.create(ExperimentCreate(scenario_text=BASE, definition_text=definition)
                          ).settings.capture is None
    with pytest.raises(InputRefused, match="capture"):
        testbed.create(ExperimentCreate(scenario_text=BASE, definition_text=definition,
                                        capture=["robot9"]))


def test_a_live_stream_of_a_run_that_captures_nothing_is_refused(tmp_path) -> None:
    from rune_master.run.lifecycle import InvalidState

    testbed = Testbed(FakeRuntime(), "t", tmp_path)
    definition = rune_definition({"rb[01-02]": "local", "gs": "local"})
    run = testbed.create(ExperimentCreate(scenario_text=BASE, definition_text=definition))
    with pytest.raises(InvalidState, match="captures nothing"):
        testbed.capture_reader(run.id, None)
