"""ΔQ → shaping spec: quantisation, diffing, layout, rules text (no kernel)."""

from __future__ import annotations

import math

import pytest

from channel.deltaq import NO_LINK, DeltaQ
from channel.shaper import rules
from channel.shaper.spec import (
    CUT,
    MIN_FRAME_BYTES,
    MIN_RATE_BPS,
    NETEM_BACKLOG_PACKETS,
    changed,
    layout_peers,
    netem_limit,
    quantise,
    quantise_rate,
    shaping_spec,
)


def dq(loss: float = 0.0, delay: float = 10.0, jitter: float = 0.0, bw: float = 2e6) -> DeltaQ:
    return DeltaQ(loss=loss, delay_ms=delay, jitter_ms=jitter, bandwidth_bps=bw)


def test_loss_is_kept_as_probability_and_reported_to_netem_in_percent() -> None:
    q = quantise(dq(loss=0.1))
    assert q.loss_ppm == 100_000
    assert q.loss_probability == pytest.approx(0.1)
    assert q.loss_percent == pytest.approx(10.0)  # not 0.1: the classic 100× bug


def test_delay_jitter_loss_quantised_to_a_tenth() -> None:
    q = quantise(dq(loss=0.12345, delay=20.04, jitter=1.26))
    assert (q.delay_us, q.jitter_us, q.loss_ppm) == (20_000, 1_300, 123_000)


def test_rate_quantised_within_one_percent_on_a_log_scale() -> None:
    for bw in (9e3, 1e5, 1.234e6, 2e6, 5.4e7, 1e10):
        assert abs(quantise_rate(bw) - bw) / bw <= 0.005 + 1e-9
    assert quantise_rate(1.0) == MIN_RATE_BPS
    assert quantise_rate(2e6) == quantise_rate(2e6 * 1.002)  # same step
    assert quantise_rate(2e6) != quantise_rate(2e6 * 1.02)


def test_cut_pairs_collapse_to_one_state() -> None:
    assert quantise(NO_LINK) is CUT
    assert quantise(dq(loss=1.0, delay=5)) == CUT
    assert quantise(dq(bw=0.0)) == CUT
    assert quantise(dq(loss=0.9996)) == CUT  # rounds to 100 %
    assert CUT.loss_percent == 100.0


@pytest.mark.parametrize(
    ("field", "value"),
    [("delay_ms", -1.0), ("jitter_ms", math.inf), ("loss", -0.1), ("loss", math.nan)],
)
def test_bad_values_name_the_field(field: str, value: float) -> None:
    args = {"loss": 0.0, "delay_ms": 1.0, "jitter_ms": 0.0, "bandwidth_bps": 1e6, field: value}
    with pytest.raises(ValueError, match=field):
        quantise(DeltaQ(**args))


def test_layout_assigns_classes_and_rejects_bad_peers() -> None:
    layout = layout_peers({"r2": "10.0.0.2", "r3": "10.0.0.3"})
    assert [p.minor for p in layout.values()] == [1, 2]
    assert layout["r3"].classid == 0x10002
    assert layout["r3"].netem_handle == 0x1002 << 16
    with pytest.raises(ValueError, match="r4"):
        layout_peers({"r2": "10.0.0.2", "r4": "10.0.0.2"})
    with pytest.raises(ValueError, match="unicast"):
        layout_peers({"r5": "224.0.0.9"})
    with pytest.raises(ValueError, match="IPv4"):
        layout_peers({"r6": "robot6"})


def test_only_changed_pairs_are_reprogrammed() -> None:
    layout = layout_peers({"a": "10.0.0.2", "b": "10.0.0.3", "c": "10.0.0.4"})
    first = shaping_spec({"a": dq(), "b": dq(), "c": NO_LINK}, layout)
    # sub-quantum wiggles on a and c; a real change on b
    second = shaping_spec(
        {"a": dq(delay=10.04), "b": dq(delay=12), "c": dq(loss=1.0, delay=99)}, layout
    )
    assert set(changed(first, second)) == {"b"}
    assert changed(first, first) == {}
    assert set(changed({}, first)) == {"a", "b", "c"}


def test_unknown_peer_in_row_is_an_error() -> None:
    layout = layout_peers({"a": "10.0.0.2"})
    with pytest.raises(KeyError, match="zz"):
        shaping_spec({"zz": dq()}, layout)


def test_netem_limit_covers_rate_times_delay() -> None:
    q = quantise(dq(delay=100, jitter=10, bw=54e6))
    assert q.rate_bps == pytest.approx(54e6, rel=0.01)
    in_flight_packets = q.rate_bps / 8 * 0.110 / MIN_FRAME_BYTES
    assert netem_limit(q) >= in_flight_packets + NETEM_BACKLOG_PACKETS
    assert netem_limit(quantise(dq(delay=0, bw=1e6))) == NETEM_BACKLOG_PACKETS


def test_nft_ruleset_drops_broadcast_multicast_and_non_peers() -> None:
    layout = layout_peers({"r2": "10.0.0.2", "r3": "10.0.0.3"})
    text = rules.nft_ruleset("r1", "eth1", layout)
    assert 'oifname != "eth1" accept' in text
    assert "fib daddr type { broadcast, multicast } drop" in text
    assert "224.0.0.0/4, 255.255.255.255 } drop" in text
    assert "ip daddr != @peers drop" in text
    assert "10.0.0.3 : 1:2" in text
    assert text.count('"rune-shaper node=r1"') >= 5
    with pytest.raises(ValueError, match="interface"):
        rules.nft_ruleset("r1", 'eth1"; flush ruleset', layout)


def test_tc_batch_baseline_lists_every_class() -> None:
    layout = layout_peers({f"r{i}": f"10.0.0.{i}" for i in range(2, 12)})
    spec = shaping_spec({p: dq(bw=3e6) for p in layout}, layout)
    text = rules.tc_htb_batch("eth1", layout, spec, "change")
    assert text.count("class change dev eth1 parent 1: classid 1:") == 10
    assert f"rate {quantise_rate(3e6)}bit" in text
    netem = rules.tc_netem_batch("eth1", layout, spec, "change")
    assert "delay 10000us 0us loss 0.0000%" in netem


def test_the_queue_rule_is_one_nfqueue_target_appended_to_the_shapers_queue_chain():
    """The nf_tables batch, decoded with pyroute2's own parser: begin, the rule, end."""
    import struct

    from pyroute2.netlink.nfnetlink.nftsocket import nft_rule_msg

    from channel.shaper import nfnetlink

    batch = nfnetlink.queue_rule(rules.NFT_FAMILY, rules.NFT_TABLE, rules.NFT_QUEUE_CHAIN, 7301)
    messages, offset = [], 0
    while offset < len(batch):
        (length,) = struct.unpack_from("=I", batch, offset)
        messages.append(batch[offset : offset + length])
        offset += length
    kinds = [struct.unpack_from("=H", m, 4)[0] for m in messages]
    assert kinds == [nfnetlink.NFNL_MSG_BATCH_BEGIN, 0x0A06, nfnetlink.NFNL_MSG_BATCH_END]
    rule = nft_rule_msg(messages[1])
    rule.decode()
    assert rule["header"]["flags"] & nfnetlink.NLM_F_APPEND
    assert rule["nfgen_family"] == nfnetlink.NFPROTO["inet"]
    assert (rule.get_attr("NFTA_RULE_TABLE"), rule.get_attr("NFTA_RULE_CHAIN")) == (
        "rune_shaper", "to_scheduler")
    (expression,) = rule.get_attr("NFTA_RULE_EXPRESSIONS")
    target = expression.get_attr("NFTA_EXPR_DATA")
    assert expression.get_attr("NFTA_EXPR_NAME") == "target"
    assert (target.get_attr("NFTA_TARGET_NAME"), target.get_attr("NFTA_TARGET_REV")) == (
        "NFQUEUE", 3)
    info = bytes.fromhex(target.get_attr("NFTA_TARGET_INFO").replace(":", ""))
    assert struct.unpack("=HHH", info[:6]) == (7301, 1, 0)  # queue 7301, one queue, no bypass
    with pytest.raises(ValueError, match="0-65535"):
        nfnetlink.queue_rule("inet", "t", "c", 70000)
    assert 'oifname != "eth1" accept' in rules.nft_queue_chain("r1", "eth1")
    with pytest.raises(ValueError, match="interface name"):
        rules.nft_queue_chain("r1", 'eth1"; flush ruleset')
