"""Each experiment's own address blocks: free of what is in use, the same for the same id."""

from __future__ import annotations

from ipaddress import IPv4Network

import pytest

from rune_master.site.subnets import (
    BLOCK_PREFIX,
    DEFAULT_POOL,
    NoFreeSubnet,
    gateway_of,
    host_routes,
    pick_subnets,
)


def test_blocks_are_disjoint_in_the_pool_and_repeatable():
    a = pick_subnets("e1234", 2, [])
    assert a == pick_subnets("e1234", 2, [])
    assert len(a) == 2 and not a[0].overlaps(a[1])
    assert all(b.subnet_of(DEFAULT_POOL) and b.prefixlen == BLOCK_PREFIX for b in a)


def test_a_stuck_network_never_blocks_the_next_run():
    first = pick_subnets("e1234", 2, [])
    # the same experiment id again, with its old networks still held by the engine
    again = pick_subnets("e1234", 2, first)
    assert not any(x.overlaps(y) for x in again for y in first)


def test_blocks_skip_the_hosts_routes_and_other_networks_but_not_the_default_route():
    start = pick_subnets("eabcd", 1, [])[0]
    used = [IPv4Network("0.0.0.0/0"), IPv4Network(f"{start.network_address}/16", strict=False)]
    block = pick_subnets("eabcd", 1, used)[0]
    assert not block.overlaps(used[1])


def test_a_full_pool_is_an_error_that_says_what_to_do():
    pool = IPv4Network("10.9.0.0/20")  # two /21 blocks
    with pytest.raises(NoFreeSubnet, match="make down"):
        pick_subnets("e1", 3, [], pool=pool)
    assert len(pick_subnets("e1", 2, [], pool=pool)) == 2


def test_gateway_is_the_first_host_address():
    assert gateway_of(IPv4Network("10.128.8.0/21")) == "10.128.8.1"


def test_host_routes_are_read_from_the_kernels_table(tmp_path):
    table = tmp_path / "route"
    table.write_text(
        "Iface\tDestination\tGateway\tFlags\tRefCnt\tUse\tMetric\tMask\tMTU\tWindow\tIRTT\n"
        "eth0\t00000000\t0100000A\t0003\t0\t0\t0\t00000000\t0\t0\t0\n"
        "docker0\t000011AC\t00000000\t0001\t0\t0\t0\t0000FFFF\t0\t0\t0\n")
    assert host_routes(table) == [IPv4Network("0.0.0.0/0"), IPv4Network("172.17.0.0/16")]
    assert host_routes(tmp_path / "missing") == []
