"""``rune verify`` against the real kernel: a namespace that still carries the shaper's table,
its queue rule in it, is found (and is not once it is gone); a raised ARP threshold is found,
and put back to what it was."""

from __future__ import annotations

import uuid

import pytest
from netnslab import NetnsLab

from channel.shaper import nfnetlink, rules
from channel.shaper.neighbours import SYSCTL, NeighbourTable, raised, read_sysctl, restore
from rune_master.ops.verify import namespace_traces, namespaces

pytestmark = [pytest.mark.root, pytest.mark.usefixtures("root_user")]

TABLE = "table inet rune_shaper {\n  chain output { type filter hook output priority 0; }\n}\n"


def test_a_namespace_left_with_the_shapers_table_and_rule_is_found():
    with NetnsLab(f"vf{uuid.uuid4().hex[:5]}", 2) as lab:
        left, _clean = lab.nodes
        left.ns.run(["nft", "-f", "-"], input=TABLE)
        left.ns.run(["nft", "-f", "-"], input=rules.nft_queue_chain("rb07", left.ifname))
        left.ns.nfnetlink(nfnetlink.queue_rule(rules.NFT_FAMILY, rules.NFT_TABLE,
                                               rules.NFT_QUEUE_CHAIN, 7307), "queue rule")
        lab_paths = {n.netns_path for n in lab.nodes}

        def found_in_lab():
            return [t for t in namespace_traces(namespaces().values()) if t.detail in lab_paths]

        found = found_in_lab()
        assert {(t.kind, t.detail) for t in found} == {("nft", left.netns_path)}
        listed = left.ns.run(["nft", "list", "table", "inet", "rune_shaper"]).stdout
        assert "queue num 7307" in listed
        left.ns.run(["nft", "-f", "-"], input=rules.nft_delete())
        assert found_in_lab() == []


def test_a_raised_arp_threshold_is_found_and_put_back(tmp_path):
    record = tmp_path / "thresholds.json"
    before = {k: read_sysctl(SYSCTL.format(k)) for k in (2, 3)}
    try:
        got = NeighbourTable(record=record).ensure(before[2])  # one more pair than fits
        assert 2 in got and read_sysctl(SYSCTL.format(2)) > before[2]
        assert raised(record)[SYSCTL.format(2)] == (before[2], got[2])
    finally:
        restore(record)
    assert {k: read_sysctl(SYSCTL.format(k)) for k in (2, 3)} == before
    assert raised(record) == {} and not record.exists()
