"""A scenario's ``faults:``: read from the YAML, resolved against the RUNE file's spaces.

Everything goes through :func:`combine` (the scenario's text and the RUNE text, as
``load_experiment`` reads them), so a problem is asserted as the user sees it:
``FILE:LINE:COL: path: message``.
"""

from __future__ import annotations

import pytest
from rune_text import rune_definition

from rune_master.definitions import DefinitionError, parse_definition, read_scenario
from rune_master.definitions.experiment import Experiment, combine

ROBOTS = tuple(f"rb{i:02d}" for i in range(1, 10))
#: 13 lines; the first fault is on line 14, the n-th on line 13 + n.
HEAD = "environment:\n  preset: indoor\nrobots:\n" + "".join(
    f"  - {{id: {r}, priority: {i}, source: [{3 * i}, 0], destination: [{3 * i}, 10]}}\n"
    for i, r in enumerate(ROBOTS, 1)) + "faults:\n"
FIRST = 14
RUNE = rune_definition({"rb[01-09]": "local"})

EXAMPLE = """\
  - {at_s: 20, kill: rb03}
  - {at_s: 30, for_s: 10, pause: rb09}
  - {at_s: 40, for_s: 10, partition: [[rb01, rb02, rb04], [rb05, rb06]]}
  - {at_s: 50, for_s: 5, isolate: rb07}
  - {at_s: 55, for_s: 5, link: {src: rb07, dst: rb08, loss: 1.0}}
  - {at_s: 60, every_s: 10, count: 3, kill: {random: 1, seed: 7}}
  - {at_s: 90, kill: map_manager}
"""


def experiment(faults: str) -> Experiment:
    return combine(lambda: read_scenario(HEAD + faults, "s.yaml"),
                   lambda: parse_definition(RUNE, "e.rune"))


def problems(faults: str) -> list[str]:
    with pytest.raises(DefinitionError) as info:
        experiment(faults)
    return [str(p) for p in info.value.problems]


def test_the_head_has_the_lines_the_assertions_count() -> None:
    assert HEAD.count("\n") == FIRST - 1
    assert HEAD.splitlines()[FIRST - 2] == "faults:"
    assert experiment("  - {at_s: 0, kill: rb01}\n").faults[0].where.line == FIRST


# -- what resolves ---------------------------------------------------------------------------

def test_the_example_resolves_ids_steps_and_places() -> None:
    faults = experiment(EXAMPLE).faults
    assert [f.id for f in faults] == ["1", "2", "3", "4", "5", "6.1", "6.2", "6.3", "7"]
    assert [f.kind for f in faults] == ["kill", "pause", "partition", "isolate", "link",
                                        "kill", "kill", "kill", "kill"]
    # step_ms 250: step = round(at_s / 0.25); the repetitions at 60, 70, 80 s
    assert [f.step for f in faults] == [80, 120, 160, 200, 220, 240, 280, 320, 360]
    assert [f.repetition for f in faults[5:8]] == [0, 1, 2]
    assert [f.index for f in faults] == [0, 1, 2, 3, 4, 5, 5, 5, 6]
    assert [(f.where.file, f.where.line) for f in faults] == \
        [("s.yaml", FIRST + i) for i in (0, 1, 2, 3, 4, 5, 5, 5, 6)]
    assert [f.for_s for f in faults[:5]] == [None, 10.0, 10.0, 5.0, 5.0]
    assert faults[0].targets == ("rb03",) and faults[1].targets == ("rb09",)
    assert faults[3].targets == ("rb07",)
    assert faults[4].link is not None and faults[4].link.fields() == {"loss": 1.0}
    assert (faults[4].link.src, faults[4].link.dst, faults[4].link.both) == \
        ("rb07", "rb08", False)


def test_the_example_partition_gets_the_unlisted_robots_as_a_last_group() -> None:
    partition = experiment(EXAMPLE).faults[2]
    assert partition.groups == (("rb01", "rb02", "rb04"), ("rb05", "rb06"),
                                ("rb03", "rb07", "rb08", "rb09"))
    cut = partition.cut_pairs(ROBOTS)
    assert ("rb01", "rb05") in cut and ("rb05", "rb01") in cut and ("rb06", "rb09") in cut
    assert ("rb01", "rb02") not in cut and ("rb07", "rb09") not in cut


def test_the_example_random_kill_is_undrawn_and_a_map_manager_kill_is_accepted() -> None:
    faults = experiment(EXAMPLE).faults
    for f in faults[5:8]:
        assert f.targets == () and f.random is not None
        assert (f.random.count, f.random.seed) == (1, 7)
        assert set(ROBOTS) <= set(f.random.among)
    assert faults[8].targets == ("map_manager",) and faults[8].kind == "kill"


def test_a_repeated_fault_steps_by_every_s_and_at_s_snaps_to_the_nearest_step() -> None:
    faults = experiment("  - {at_s: 0.3, every_s: 0.6, count: 4, for_s: 0.5, isolate: rb01}\n"
                        ).faults
    # 0.3 / 0.25 = 1.2 → step 1; then 1 + round(r·0.6 / 0.25) = 1, 3 (2.4), 6 (4.8), 8 (7.2)
    assert [f.step for f in faults] == [1, 3, 6, 8]
    assert [f.id for f in faults] == ["1.1", "1.2", "1.3", "1.4"]
    assert faults[0].heal_step(0.25) == 3  # 0.5 s = 2 steps


@pytest.mark.parametrize(("target", "expect"), [
    ("rb0[1-3]", ("rb01", "rb02", "rb03")),     # a glob character class
    ("rb[04-06]", ("rb04", "rb05", "rb06")),   # a RUNE range
    ("rb*", ROBOTS),
    ("rb0?", ROBOTS),
    ("rb05", ("rb05",)),
])
def test_patterns_and_ranges_expand_as_in_the_rune_file(target: str, expect: tuple) -> None:
    assert experiment(f"  - {{at_s: 1, isolate: '{target}'}}\n").faults[0].targets == expect
    assert experiment(f"  - {{at_s: 1, kill: '{target}'}}\n").faults[0].targets == expect
    rest = tuple(r for r in ROBOTS if r not in expect)
    if rest:  # a partition of every robot into one group has one side (an error, below)
        partition = experiment(f"  - {{at_s: 1, partition: [['{target}']]}}\n").faults[0]
        assert partition.groups == (expect, rest)


def test_a_glob_among_the_spaces_matches_the_map_manager_for_a_kill_only() -> None:
    kill = experiment("  - {at_s: 1, kill: '*'}\n").faults[0]
    assert kill.targets == ("map_manager", *ROBOTS)
    isolate = experiment("  - {at_s: 1, isolate: '*'}\n").faults[0]
    assert isolate.targets == ROBOTS


def test_a_random_pick_among_a_pattern_keeps_what_the_pattern_matches() -> None:
    f = experiment("  - {at_s: 1, pause: {random: 2, seed: 3, among: 'rb0[1-3]'}, for_s: 1}\n"
                   ).faults[0]
    assert f.random is not None and f.random.among == ("rb01", "rb02", "rb03")
    assert (f.random.count, f.random.seed) == (2, 3)


# -- what does not resolve --------------------------------------------------------------------

@pytest.mark.parametrize(("fault", "where", "message"), [
    # an unknown space, with a did-you-mean
    ("{at_s: 1, kill: rb10}", "14:21: faults[0].kill",
     "unknown space 'rb10': no SPACE defines it; did you mean 'rb09'?"),
    ("{at_s: 1, isolate: rb1}", "14:24: faults[0].isolate",
     "unknown space 'rb1': no SPACE defines it; did you mean 'rb01'?"),
    ("{at_s: 1, kill: 'rb[08-12]'}", "14:21: faults[0].kill",
     "unknown space 'rb10' and 2 more (from range 'rb[08-12]')"),
    ("{at_s: 1, kill: 'xx*'}", "14:21: faults[0].kill", "pattern 'xx*' matches no space"),
    ("{at_s: 1, link: {src: rb01, dst: rb99, loss: 1}}", "14:38: faults[0].link.dst",
     "unknown robot 'rb99'"),
    # an empty partition group
    ("{at_s: 1, partition: [[rb01], []]}", "14:35: faults[0].partition[1]",
     "List should have at least 1 item"),
    ("{at_s: 1, partition: []}", "14:26: faults[0].partition", "List should have at least 1"),
    # for_s must be positive
    ("{at_s: 1, for_s: 0, isolate: rb01}", "14:22: faults[0].for_s",
     "Input should be greater than 0"),
    ("{at_s: 1, for_s: -1, isolate: rb01}", "14:22: faults[0].for_s",
     "Input should be greater than 0"),
    ("{at_s: -1, kill: rb01}", "14:12: faults[0].at_s",
     "Input should be greater than or equal to 0"),
    # kinds and their fields
    ("{at_s: 1, for_s: 2, kill: rb01}", "14:5: faults[0]", "a kill does not heal: no for_s"),
    ("{at_s: 1, pause: rb01}", "14:5: faults[0]", "a pause needs for_s"),
    ("{at_s: 1, for_s: 1, pause: rb01, kill: rb02}", "14:5: faults[0]",
     "give exactly one of kill, pause, partition, isolate, link (got kill, pause)"),
    ("{at_s: 1}", "14:5: faults[0]", "give exactly one of kill, pause, partition, isolate, link"),
    ("{at_s: 1, count: 3, kill: rb01}", "14:5: faults[0]", "count 3 needs every_s"),
    ("{at_s: 1, every_s: 1, count: 2, for_s: 2, isolate: rb01}", "14:5: faults[0]",
     "for_s (2) is longer than every_s (1)"),
    ("{at_s: 1, kill: rb01, colour: red}", "14:27: faults[0].colour", "unknown field"),
    # network faults act on robots only
    ("{at_s: 1, isolate: map_manager}", "14:24: faults[0].isolate",
     "'map_manager' is not a robot"),
    ("{at_s: 1, link: {src: map_manager, dst: rb01, loss: 1}}", "14:27: faults[0].link.src",
     "'map_manager' is not a robot"),
    ("{at_s: 1, link: {src: rb01, dst: map_manager, loss: 1}}", "14:38: faults[0].link.dst",
     "'map_manager' is not a robot"),
    # partitions
    ("{at_s: 1, partition: [[rb01, rb02], [rb02]]}", "14:42: faults[0].partition[1][0]",
     "'rb02' is in group 1 and group 2; a robot is on one side of a partition"),
    ("{at_s: 1, partition: [['rb0[1-3]'], [rb03]]}", "14:42: faults[0].partition[1][0]",
     "'rb03' is in group 1 and group 2"),
    ("{at_s: 1, partition: [['rb*']]}", "14:26: faults[0].partition",
     "a partition needs two sides: these groups hold every robot in one"),
    ("{at_s: 1, partition: [['rb0[1-5]', 'rb0[6-9]']]}", "14:26: faults[0].partition",
     "a partition needs two sides"),
    # links
    ("{at_s: 1, link: {src: rb01, dst: rb01, loss: 1}}", "14:38: faults[0].link.dst",
     "a link from 'rb01' to itself"),
    ("{at_s: 1, link: {src: rb01, dst: rb02}}", "14:21: faults[0].link",
     "give at least one of loss, delay_ms, jitter_ms, bandwidth_bps"),
    ("{at_s: 1, link: {src: rb01, dst: rb02, loss: 1.5}}", "14:50: faults[0].link.loss",
     "Input should be less than or equal to 1"),
    # a random pick of more than the pattern matches
    ("{at_s: 1, kill: {random: 4, among: 'rb0[1-3]'}}", "14:30: faults[0].kill.random",
     "4 to pick, but 'rb0[1-3]' matches 3"),
    ("{at_s: 1, kill: {random: 1, among: 'zz*'}}", "14:40: faults[0].kill.among",
     "pattern 'zz*' matches no space"),
    # a file fault needs at_s
    ("{kill: rb01}", "14:5: faults[0].at_s", "a fault in the scenario file needs at_s"),
    ("{for_s: 1, isolate: rb01}", "14:5: faults[0].at_s", "needs at_s"),
])
def test_a_bad_fault_is_one_problem_at_its_line_column_and_field(
        fault: str, where: str, message: str) -> None:
    found = problems(f"  - {fault}\n")
    assert len(found) == 1, found
    assert found[0].startswith(f"s.yaml:{where}: "), found
    assert message in found[0], found


def test_a_partition_naming_the_map_manager_says_it_is_not_a_robot() -> None:
    found = problems("  - {at_s: 1, partition: [[map_manager], [rb01]]}\n")
    assert len(found) == 1, found
    assert found[0].startswith("s.yaml:14:28: faults[0].partition[0][0]: "), found
    assert "'map_manager' is not a robot" in found[0], found


def test_every_fault_that_does_not_resolve_is_reported_at_its_own_line() -> None:
    found = problems("  - {at_s: 1, kill: rb01}\n"
                     "  - {at_s: 1, kill: rb10}\n"
                     "  - {at_s: 2, kill: rb02}\n"
                     "  - {at_s: 1, isolate: map_manager}\n"
                     "  - {at_s: 1, for_s: 2, pause: rb04}\n"
                     "  - {at_s: 2, for_s: 2, pause: rb04}\n")
    assert [p.split(": ")[0] for p in found] == ["s.yaml:15:21", "s.yaml:17:24", "s.yaml:19:5"]
    assert found[0].startswith("s.yaml:15:21: faults[1].kill: unknown space 'rb10'")
    assert found[1].startswith("s.yaml:17:24: faults[3].isolate: 'map_manager' is not a robot")
    assert found[2].startswith("s.yaml:19:5: faults[5]: contradicts faults[4] (line 18)")


def test_a_schema_error_in_one_fault_is_reported_without_the_others_resolved() -> None:
    """The schema is checked first (with the scenario's other fields); names are resolved
    against the RUNE file only once the whole file passes it."""
    found = problems("  - {at_s: 1, kill: rb10}\n  - {at_s: 1, pause: rb03}\n")
    assert found == ["s.yaml:15:5: faults[1]: a pause needs for_s (how long the container "
                     "stays frozen)"]


def test_a_robot_mismatch_is_reported_before_the_faults_are_looked_at() -> None:
    """The RUNE file lacks rb09: the cross-check's problem, not a fault's 'unknown space'."""
    with pytest.raises(DefinitionError) as info:
        combine(lambda: read_scenario(HEAD + "  - {at_s: 1, kill: rb09}\n", "s.yaml"),
                lambda: parse_definition(rune_definition({"rb[01-08]": "local"}), "e.rune"))
    text = [str(p) for p in info.value.problems]
    assert len(text) == 1 and "robot 'rb09' has no SPACE in e.rune" in text[0], text


# -- contradictions ---------------------------------------------------------------------------
# Each pair: the second item overlaps the first in time (rejected at the second's line), then
# the same two with the second starting exactly when the first ends (accepted). Step 0.25 s:
# a fault at_s 1, for_s 2 holds steps [4, 12); at_s 2 is step 8, at_s 3 is step 12.

CONTRADICTIONS = [
    pytest.param("{at_s: 1, for_s: 2, pause: rb01}", "{at_s: 2, for_s: 2, pause: rb01}",
                 "{at_s: 3, for_s: 2, pause: rb01}", "rb01 is paused twice at once",
                 id="two pauses of one robot"),
    pytest.param("{at_s: 1, for_s: 2, pause: 'rb0[1-3]'}", "{at_s: 2, for_s: 2, pause: rb03}",
                 "{at_s: 3, for_s: 2, pause: rb03}", "rb03 is paused twice at once",
                 id="two pauses, one by pattern"),
    pytest.param("{at_s: 1, for_s: 2, pause: rb01}", "{at_s: 2.5, kill: rb01}",
                 "{at_s: 3, kill: rb01}",
                 "rb01 is killed while paused (the pause could not heal)",
                 id="a kill inside a pause"),
    pytest.param("{at_s: 1, for_s: 2, partition: [[rb01]]}",
                 "{at_s: 2, for_s: 2, partition: [[rb05, rb06]]}",
                 "{at_s: 3, for_s: 2, partition: [[rb05, rb06]]}",
                 "two partitions at once (heal one before the next)",
                 id="two partitions"),
    pytest.param("{at_s: 1, for_s: 2, link: {src: rb01, dst: rb02, loss: 0.5}}",
                 "{at_s: 2, for_s: 2, link: {src: rb01, dst: rb02, loss: 0.2, delay_ms: 9}}",
                 "{at_s: 3, for_s: 2, link: {src: rb01, dst: rb02, loss: 0.2, delay_ms: 9}}",
                 "rb01→rb02 loss is set by both", id="two links setting loss"),
    pytest.param("{at_s: 1, for_s: 2, link: {src: rb01, dst: rb02, loss: 0.5}}",
                 "{at_s: 2, for_s: 2, link: {src: rb02, dst: rb01, loss: 0.2, both: true}}",
                 "{at_s: 3, for_s: 2, link: {src: rb02, dst: rb01, loss: 0.2, both: true}}",
                 "rb01→rb02 loss is set by both", id="a both-ways link over a one-way one"),
    pytest.param("{at_s: 1, for_s: 2, isolate: rb01}",
                 "{at_s: 2, for_s: 2, link: {src: rb02, dst: rb01, delay_ms: 20}}",
                 "{at_s: 3, for_s: 2, link: {src: rb02, dst: rb01, delay_ms: 20}}",
                 "rb02→rb01 is cut by the isolate and set by the link fault",
                 id="a link an isolation cuts"),
    pytest.param("{at_s: 1, for_s: 2, partition: [[rb01, rb02]]}",
                 "{at_s: 2, for_s: 2, link: {src: rb02, dst: rb03, jitter_ms: 5}}",
                 "{at_s: 3, for_s: 2, link: {src: rb02, dst: rb03, jitter_ms: 5}}",
                 "rb02→rb03 is cut by the partition and set by the link fault",
                 id="a link a partition cuts"),
]


@pytest.mark.parametrize(("first", "overlapping", "after", "why"), CONTRADICTIONS)
def test_a_contradiction_is_one_problem_at_the_later_fault(
        first: str, overlapping: str, after: str, why: str) -> None:
    found = problems(f"  - {first}\n  - {overlapping}\n")
    assert found == [f"s.yaml:{FIRST + 1}:5: faults[1]: contradicts faults[0] "
                     f"(line {FIRST}): {why}"]


@pytest.mark.parametrize(("first", "overlapping", "after", "why"), CONTRADICTIONS)
def test_the_same_two_faults_one_after_the_other_are_accepted(
        first: str, overlapping: str, after: str, why: str) -> None:
    faults = experiment(f"  - {first}\n  - {after}\n").faults
    assert [f.step for f in faults] == [4, 12]


@pytest.mark.parametrize(("first", "overlapping", "after", "why"), CONTRADICTIONS)
def test_a_contradiction_is_found_whichever_order_the_file_lists_them(
        first: str, overlapping: str, after: str, why: str) -> None:
    """Listed later-first, the problem is still at the fault that starts later (line 14)."""
    found = problems(f"  - {overlapping}\n  - {first}\n")
    assert len(found) == 1 and found[0].startswith(
        f"s.yaml:{FIRST}:5: faults[0]: contradicts faults[1] (line {FIRST + 1}): "), found


def test_a_contradiction_across_a_gap_names_the_right_lines() -> None:
    found = problems("  - {at_s: 1, for_s: 4, pause: rb01}\n"
                     "  - {at_s: 1, kill: rb05}\n"
                     "  - {at_s: 3, for_s: 1, pause: rb01}\n")
    assert found == [f"s.yaml:{FIRST + 2}:5: faults[2]: contradicts faults[0] (line {FIRST}): "
                     "rb01 is paused twice at once"]


def test_a_network_fault_without_for_s_holds_until_the_end() -> None:
    """A network fault without for_s holds until the end: a later partition contradicts it."""
    found = problems("  - {at_s: 1, partition: [[rb01]]}\n"
                     "  - {at_s: 500, for_s: 1, partition: [[rb02]]}\n")
    assert len(found) == 1 and "two partitions at once" in found[0], found


def test_two_link_faults_on_one_pair_setting_different_fields_are_accepted() -> None:
    faults = experiment("  - {at_s: 1, for_s: 2, link: {src: rb01, dst: rb02, loss: 0.5}}\n"
                        "  - {at_s: 2, for_s: 2, link: {src: rb01, dst: rb02, delay_ms: 20}}\n"
                        "  - {at_s: 2, for_s: 2, link: {src: rb02, dst: rb01, loss: 0.3}}\n"
                        ).faults
    assert [f.id for f in faults] == ["1", "2", "3"]


def test_faults_on_different_targets_at_once_are_accepted() -> None:
    faults = experiment("  - {at_s: 1, for_s: 2, pause: rb01}\n"
                        "  - {at_s: 1, for_s: 2, pause: rb02}\n"
                        "  - {at_s: 1, kill: rb03}\n"
                        "  - {at_s: 1, for_s: 2, isolate: rb04}\n"
                        "  - {at_s: 1, for_s: 2, link: {src: rb05, dst: rb06, loss: 1}}\n"
                        "  - {at_s: 1, for_s: 2, partition: [[rb05, rb06]]}\n").faults
    assert len(faults) == 6


def test_a_repeated_pause_longer_than_its_period_is_one_clear_problem() -> None:
    found = problems("  - {at_s: 10, every_s: 1, count: 3, for_s: 2, pause: rb01}\n")
    assert len(found) == 1, found
    assert found[0].startswith("s.yaml:14:5: faults[0]: "), found
    assert "for_s (2) is longer than every_s (1)" in found[0], found


def test_a_repeated_pause_within_its_period_is_accepted() -> None:
    faults = experiment("  - {at_s: 10, every_s: 2, count: 3, for_s: 1, pause: rb01}\n").faults
    assert [f.step for f in faults] == [40, 48, 56]
