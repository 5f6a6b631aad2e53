"""RUNE definition files: the thesis' Appendix C, the compact forms, the module registry, errors."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rune_master.definitions import (
    DefinitionError,
    ExperimentDefinition,
    ModuleRegistry,
    Space,
    UnknownModuleError,
    default_registry,
    expand_range,
    parse_definition,
)
from rune_master.definitions.rune import MAX_SPACES

# Appendix C of the thesis, character for character (blank lines, and no space after the
# second comma of robot2's SPACE, as printed).
APPENDIX_C = """BGNSPACELIST

SPACE(map_manager, 172.16.3.1, map_manager.so.1)

SPACE(robot1, 172.16.3.2, robot.so.1)

SPACE(robot2, 172.16.3.3,robot.so.1)

ENDSPACELIST

BGNCONDUITLIST

CONDUIT(robot1, map_manager)

CONDUIT(robot2, map_manager)

CONDUIT(map_manager, robot1)

CONDUIT(map_manager, robot2)

CONDUIT(robot1, robot2)

CONDUIT(robot2, robot1)

ENDCONDUITLIST
"""


def problems_of(text: str, file: str = "exp.rune") -> list[str]:
    with pytest.raises(DefinitionError) as info:
        parse_definition(text, file)
    return [str(p) for p in info.value.problems]


def one_problem(text: str) -> str:
    found = problems_of(text)
    assert len(found) == 1, found
    return found[0]


def test_appendix_c_parses_to_its_spaces_and_conduits() -> None:
    d = parse_definition(APPENDIX_C, "appendix_c.rune")
    assert [(s.name, s.host, s.module) for s in d.spaces] == [
        ("map_manager", "172.16.3.1", "map_manager.so.1"),
        ("robot1", "172.16.3.2", "robot.so.1"),
        ("robot2", "172.16.3.3", "robot.so.1"),
    ]
    assert d.conduits == frozenset({
        ("robot1", "map_manager"), ("robot2", "map_manager"), ("map_manager", "robot1"),
        ("map_manager", "robot2"), ("robot1", "robot2"), ("robot2", "robot1"),
    })
    assert [s.kind for s in d.spaces] == ["map_manager", "robot", "robot"]
    assert d.space("robot2").image == "robot" and d.space("map_manager").image == "mapmanager"


def test_appendix_c_without_blank_lines_and_with_comments_is_the_same() -> None:
    compact = "\n".join(line for line in APPENDIX_C.splitlines() if line)
    commented = "# the thesis' example\n" + APPENDIX_C.replace("ENDSPACELIST", "ENDSPACELIST // x")
    assert parse_definition(compact) == parse_definition(APPENDIX_C)
    assert parse_definition(commented) == parse_definition(APPENDIX_C)


def test_conduits_are_directed_and_helpers_answer_from_them() -> None:
    d = parse_definition("""BGNSPACELIST
SPACE(mm, local, map_manager.so.1)
SPACE(a, local, robot.so.1)
SPACE(b, local, robot.so.1)
ENDSPACELIST
BGNCONDUITLIST
CONDUIT(a, mm)
CONDUIT(mm, a)
CONDUIT(a, b)
ENDCONDUITLIST""")
    assert d.connected("a", "b") and not d.connected("b", "a")
    assert d.linked("a", "mm") and not d.linked("a", "b")
    assert d.peers("a") == ("mm", "b") and d.peers("b") == ()
    assert [s.name for s in d.robots] == ["a", "b"] and [s.name for s in d.map_managers] == ["mm"]
    assert "a" in d and "zz" not in d


def test_name_range_expands_with_padding_and_host_ranges_pair_up() -> None:
    assert expand_range("rb[001-003]") == ["rb001", "rb002", "rb003"]
    assert expand_range("rb[8-11]x") == ["rb8x", "rb9x", "rb10x", "rb11x"]
    assert expand_range("plain") == ["plain"]
    d = parse_definition("""BGNSPACELIST
SPACE(map_manager, local, map_manager.so.1)
SPACE(rb[01-03], 10.0.0.[11-13], robot.so.1)
ENDSPACELIST
BGNCONDUITLIST
CONDUIT(rb[01-02], map_manager)
ENDCONDUITLIST""")
    assert [(s.name, s.host) for s in d.robots] == [
        ("rb01", "10.0.0.11"), ("rb02", "10.0.0.12"), ("rb03", "10.0.0.13")]
    assert d.conduits == {("rb01", "map_manager"), ("rb02", "map_manager")}


def test_patterns_expand_to_every_ordered_pair_without_self_conduits() -> None:
    n = 100
    d = parse_definition(f"""BGNSPACELIST
SPACE(map_manager, local, map_manager.so.1)
SPACE(rb[001-{n:03d}], local, robot.so.1)
ENDSPACELIST
BGNCONDUITLIST
CONDUIT(rb*, map_manager)
CONDUIT(map_manager, rb*)
CONDUIT(rb*, rb*)
ENDCONDUITLIST""")
    assert len(d.robots) == n
    assert len(d.conduits) == n * (n - 1) + 2 * n
    assert all(a != b for a, b in d.conduits)
    assert d.connected("rb042", "rb007") and d.connected("map_manager", "rb100")
    assert parse_definition("""BGNSPACELIST
SPACE(m, local, map_manager.so.1)
SPACE(rb1, local, robot.so.1)
SPACE(rc1, local, robot.so.1)
ENDSPACELIST
BGNCONDUITLIST
CONDUIT(r?1, m)
CONDUIT(r[b]*, rc1)
ENDCONDUITLIST""").conduits == {("rb1", "m"), ("rc1", "m"), ("rb1", "rc1")}


def test_module_section_adds_patterns_that_override_the_defaults() -> None:
    d = parse_definition("""BGNMODULELIST
MODULE(robot.so.2, robot, my/robot:2.0)
MODULE(sniffer.so.*, space, my/sniffer)
ENDMODULELIST
BGNSPACELIST
SPACE(map_manager, local, map_manager.so.1)
SPACE(old, local, robot.so.1)
SPACE(new, local, robot.so.2)
SPACE(tap, node2, sniffer.so.1)
ENDSPACELIST
BGNCONDUITLIST
CONDUIT(*, tap)
ENDCONDUITLIST""")
    assert d.space("old").image == "robot"
    assert (d.space("new").kind, d.space("new").image) == ("robot", "my/robot:2.0")
    assert (d.space("tap").kind, d.space("tap").host) == ("space", "node2")
    assert d.peers("old") == ("tap",)


def test_registry_is_an_instance_and_lists_valid_modules_on_error() -> None:
    registry = default_registry()
    registry.register("camera.so.*", "space", "lab/camera")
    assert registry.resolve("camera.so.3").image == "lab/camera"
    with pytest.raises(UnknownModuleError, match=r"valid modules: map_manager\.so\.\*, robot\.so"):
        default_registry().resolve("camera.so.3")
    with pytest.raises(ValueError, match="valid kinds: map_manager, robot, space"):
        ModuleRegistry().register("x.so", "printer", "x")
    text = "BGNSPACELIST\nSPACE(c, local, camera.so.1)\nSPACE(d, local, camera.so.2)\n" \
           "ENDSPACELIST\nBGNCONDUITLIST\nCONDUIT(c, d)\nENDCONDUITLIST\n"
    assert parse_definition(text, registry=registry).space("c").kind == "space"
    assert "unknown module 'camera.so.1'" in problems_of(text)[0]


# --- errors: each names file, line and column -------------------------------------------


def test_duplicate_space_is_reported_at_the_second_definition() -> None:
    text = APPENDIX_C.replace("SPACE(robot2, 172.16.3.3,robot.so.1)",
                              "SPACE(robot1, 172.16.3.3,robot.so.1)")
    problem = problems_of(text)[0]
    assert problem.startswith("exp.rune:7:7: duplicate space 'robot1'")
    assert "first defined at exp.rune:5:7" in problem


def test_duplicate_space_from_a_range() -> None:
    text = ("BGNSPACELIST\nSPACE(rb05, local, robot.so.1)\nSPACE(rb[01-09], local, robot.so.1)\n"
            "ENDSPACELIST\nBGNCONDUITLIST\nCONDUIT(rb01, rb05)\nENDCONDUITLIST\n")
    assert one_problem(text).startswith("exp.rune:3:7: duplicate space 'rb05'")


def test_unknown_space_in_a_conduit_names_its_column_and_a_close_name() -> None:
    text = APPENDIX_C.replace("CONDUIT(robot1, robot2)", "CONDUIT(robot1, robot3)")
    assert one_problem(text) == ("exp.rune:21:17: unknown space 'robot3': no SPACE defines it; "
                                 "did you mean 'robot2'?")


def test_pattern_or_range_matching_nothing_is_an_error() -> None:
    text = APPENDIX_C.replace("CONDUIT(robot1, robot2)", "CONDUIT(rb*, robot2)")
    assert one_problem(text) == "exp.rune:21:9: pattern 'rb*' matches no space"
    text = APPENDIX_C.replace("CONDUIT(robot1, robot2)", "CONDUIT(robot[1-3], robot2)")
    assert one_problem(text).startswith("exp.rune:21:9: unknown space 'robot3' (from range")


def test_empty_lists_are_errors_at_their_opening_line() -> None:
    text = "BGNSPACELIST\nENDSPACELIST\n\nBGNCONDUITLIST\n  ENDCONDUITLIST\n"
    assert problems_of(text) == [
        "exp.rune:1:1: empty SPACE list: expected at least one SPACE(…)",
        "exp.rune:4:1: empty CONDUIT list: expected at least one CONDUIT(…)",
    ]


def test_bad_tokens_say_what_was_expected() -> None:
    cases = {
        "SPACE(robot1, 172.16.3.2, robot.so.1)": (
            "SPACE(robot1 172.16.3.2, robot.so.1)", "exp.rune:5:14: expected ',' or ')', "
                                                    "found '172.16.3.2'"),
        "CONDUIT(robot1, map_manager)": (
            "CONDUIT robot1, map_manager)", "exp.rune:13:9: expected '(' after CONDUIT, "
                                            "found 'robot1'"),
        "CONDUIT(robot2, map_manager)": (
            "CONDUIT(robot2, , map_manager)", "exp.rune:15:17: expected CONDUIT's to, found ','"),
        "SPACE(map_manager, 172.16.3.1, map_manager.so.1)": (
            "SPACE(map_manager, 172.16.3.1)", "exp.rune:3:1: SPACE takes 3 arguments "
                                              "(name, host, module), got 2"),
        "ENDCONDUITLIST": ("", "exp.rune:26:1: expected ENDCONDUITLIST before end of file "
                               "(BGNCONDUITLIST at exp.rune:11:1)"),
        "BGNSPACELIST": ("BGNSPACELISTS", "exp.rune:1:1: expected BGNSPACELIST or "
                                          "BGNCONDUITLIST or BGNMODULELIST, found 'BGNSPACELISTS'"),
    }
    for original, (broken, expected) in cases.items():
        found = problems_of(APPENDIX_C.replace(original, broken))
        assert found[0] == expected, (broken, found)


def test_semantic_argument_errors_point_at_the_argument() -> None:
    base = "BGNSPACELIST\nSPACE({}, {}, {})\nSPACE(b, local, robot.so.1)\n" \
           "SPACE(c, local, robot.so.1)\nENDSPACELIST\nBGNCONDUITLIST\nCONDUIT(b, c)\n" \
           "ENDCONDUITLIST\n"
    assert one_problem(base.format("9lives", "local", "robot.so.1")).startswith(
        "exp.rune:2:7: bad space name '9lives'")
    assert one_problem(base.format("a", "local", "printer.so")).startswith(
        "exp.rune:2:17: unknown module 'printer.so'; valid modules: map_manager.so.*, robot.so.*")
    assert one_problem(base.format("a", "@home", "robot.so.1")).startswith(
        "exp.rune:2:10: bad host '@home'")
    assert one_problem(base.format("rb[9-1]", "local", "robot.so.1")).startswith(
        "exp.rune:2:7: range [9-1] in 'rb[9-1]' runs backwards")
    assert one_problem(base.format(f"r[1-{MAX_SPACES + 1}]", "local", "robot.so.1")).startswith(
        f"exp.rune:2:7: range [1-{MAX_SPACES + 1}] has {MAX_SPACES + 1} names")


def test_self_and_duplicate_conduits_are_errors() -> None:
    text = APPENDIX_C.replace("CONDUIT(robot1, robot2)", "CONDUIT(robot1, robot1)")
    assert one_problem(text) == "exp.rune:21:1: conduit from 'robot1' to itself"
    text = APPENDIX_C.replace("CONDUIT(robot1, robot2)", "CONDUIT(robot1, map_manager)")
    assert one_problem(text) == ("exp.rune:21:1: duplicate conduit (robot1, map_manager) "
                                 "(first at exp.rune:13:1)")


def test_missing_sections_and_several_problems_at_once() -> None:
    assert problems_of("") == [
        "exp.rune:1:1: missing BGNSPACELIST … ENDSPACELIST section",
        "exp.rune:1:1: missing BGNCONDUITLIST … ENDCONDUITLIST section",
    ]
    text = APPENDIX_C.replace("robot.so.1)\n\nSPACE(robot2", "robt.so.1)\n\nSPACE(robot2") \
        .replace("CONDUIT(robot2, robot1)", "CONDUIT(robot2, robot9)")
    found = problems_of(text)
    assert [p.split(": ")[0] for p in found] == ["exp.rune:5:27", "exp.rune:23:17"]


def test_definition_rejects_inconsistent_data_built_by_hand() -> None:
    space = Space("a", "local", "robot.so.1", "robot", "robot")
    with pytest.raises(ValueError, match="unknown space"):
        ExperimentDefinition((space,), frozenset({("a", "b")}))
    with pytest.raises(ValueError, match="unique"):
        ExperimentDefinition((space, space), frozenset())


# --- robustness -------------------------------------------------------------------------

_alphabet = st.sampled_from(list("(),#/ \n\t\r*?[]-0123456789abrSPACEONDUITLISTBGNMODULE.:_"))
_pieces = st.sampled_from([
    "BGNSPACELIST", "ENDSPACELIST", "BGNCONDUITLIST", "ENDCONDUITLIST", "BGNMODULELIST",
    "ENDMODULELIST", "SPACE(", "CONDUIT(", "MODULE(", "rb[01-10]", "rb*", "local", "robot.so.1",
    "map_manager.so.1", "map_manager", ", ", ")", "\n", "# c\n", "[0-99999999999]", "robot",
])
_VALID = APPENDIX_C.replace("robot2, 172.16.3.3", "rb[1-3], 10.0.0.[1-3]") + \
    "BGNMODULELIST\nMODULE(x.so.*, space, x)\nENDMODULELIST\n"


@st.composite
def _mutants(draw: st.DrawFn) -> str:
    """A valid file cut short, or with a few characters deleted, replaced or inserted."""
    text = _VALID.replace("CONDUIT(robot2, robot1)", "CONDUIT(rb*, robot1)")
    if draw(st.booleans()):
        return text[: draw(st.integers(0, len(text)))]
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(text)))
        cut = draw(st.integers(0, 3))
        text = text[:i] + draw(st.sampled_from(["", "(", ")", ",", " ", "\n", "x", "*", "#"])) + \
            text[i + cut:]
    return text


_texts = st.one_of(
    st.text(),
    st.text(alphabet=_alphabet),
    st.lists(st.one_of(_pieces, st.text(max_size=3)), max_size=40).map("".join),
    _mutants(),
)


def test_truncated_statements_are_positioned_errors() -> None:
    assert problems_of("BGNSPACELIST SPACE(a") == [
        "exp.rune:1:21: expected ',' or ')', found end of file",
        "exp.rune:1:21: expected ENDSPACELIST before end of file (BGNSPACELIST at exp.rune:1:1)",
        "exp.rune:1:21: missing BGNCONDUITLIST … ENDCONDUITLIST section",
    ]
    assert problems_of("BGNSPACELIST\nSPACE")[0] == \
        "exp.rune:2:6: expected '(' after SPACE, found end of file"


@settings(max_examples=400, deadline=None)
@given(_texts)
def test_any_text_gives_a_definition_or_positioned_errors(text: str) -> None:
    try:
        d = parse_definition(text, "fuzz.rune")
    except DefinitionError as exc:
        assert exc.problems
        lines = text.split("\n")
        for p in exc.problems:
            assert p.where.file == "fuzz.rune" and p.message
            assert 1 <= p.where.line <= len(lines)
            assert 1 <= p.where.col <= len(lines[p.where.line - 1]) + 1
    else:
        assert d.spaces and d.conduits
        assert all(a in d and b in d for a, b in d.conduits)
