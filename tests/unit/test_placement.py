"""Where each SPACE runs: its host field against the engine's nodes, or an error at the host."""

from __future__ import annotations

import pytest

from rune_master.definitions import DefinitionError, parse_definition
from rune_master.site.placement import Node, place

NODES = [Node("node1", "10.199.0.11"), Node("node2", "10.199.0.12"), Node("node3", "10.199.0.13")]


def definition(*spaces: str):
    body = "\n".join(spaces)
    return parse_definition(f"BGNSPACELIST\n{body}\nENDSPACELIST\nBGNCONDUITLIST\n"
                            "CONDUIT(rb*, map_manager)\nENDCONDUITLIST\n", "exp.rune")


def test_local_is_the_masters_node_and_a_single_engine_stays_single():
    d = definition("SPACE(map_manager, local, map_manager.so.1)",
                   "SPACE(rb[01-03], local, robot.so.1)")
    p = place(d, [Node("vm")], local="vm")
    assert set(p.of.values()) == {"vm"} and not p.spans_nodes and p.nodes == ["vm"]


def test_pinned_by_name_or_address_and_compact_forms():
    d = definition("SPACE(map_manager, local, map_manager.so.1)",
                   "SPACE(rb[001-050], node2, robot.so.1)",
                   "SPACE(rb[051-052], 10.199.0.13, robot.so.1)")
    p = place(d, NODES, local="node1")
    assert p.of["map_manager"] == "node1" and p.spans_nodes
    assert {p.of[f"rb{i:03d}"] for i in range(1, 51)} == {"node2"}
    assert p.of["rb051"] == p.of["rb052"] == "node3"


def test_any_spreads_evenly_around_the_pinned_ones_and_is_deterministic():
    d = definition("SPACE(map_manager, node1, map_manager.so.1)",
                   "SPACE(rb[01-08], any, robot.so.1)")
    p = place(d, NODES, local="node1")
    counts = {n: len(p.spaces_on(n)) for n in p.nodes}
    assert counts == {"node1": 3, "node2": 3, "node3": 3}
    assert p == place(d, list(reversed(NODES)), local="node1")
    assert p.of["rb01"] == "node2"  # node1 already holds the Map Manager


def test_an_unknown_or_unready_node_is_an_error_at_its_host_naming_the_nodes():
    d = definition("SPACE(map_manager, local, map_manager.so.1)",
                   "SPACE(rb01, node9, robot.so.1)",
                   "SPACE(rb02, node3, robot.so.1)")
    nodes = [*NODES[:2], Node("node3", "10.199.0.13", ready=False, why_not="down")]
    with pytest.raises(DefinitionError) as e:
        place(d, nodes, local="node1")
    first, second = (str(p) for p in e.value.problems)
    assert first.startswith("exp.rune:3:13: SPACE rb01: no node 'node9'")  # at the host
    assert "node1 (10.199.0.11): ready" in first and "node3 (10.199.0.13): down" in first
    assert second.startswith("exp.rune:4:13: SPACE rb02: node 'node3' cannot take spaces")


def test_the_thesis_addresses_on_a_single_engine_say_what_to_write_instead():
    d = definition("SPACE(map_manager, 172.16.3.1, map_manager.so.1)",
                   "SPACE(rb01, local, robot.so.1)")
    with pytest.raises(DefinitionError, match=r"no node '172\.16\.3\.1'.*vm: ready.*'local'"):
        place(d, [Node("vm")], local="vm")


def test_any_with_no_ready_node_is_an_error():
    d = definition("SPACE(map_manager, any, map_manager.so.1)", "SPACE(rb01, any, robot.so.1)")
    with pytest.raises(DefinitionError, match="no ready node to place map_manager"):
        place(d, [Node("node1", ready=False, why_not="drain")], local="node1")
