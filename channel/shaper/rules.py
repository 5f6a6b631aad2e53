"""Text the shaper hands to nft, iptables and tc: pure functions of the layout.

The per-sender nft table ``inet rune_shaper`` does, on the experiment interface's egress:

* IPv4 broadcast and multicast: dropped. Per-pair shaping on the sender's egress gives each
  frame one ΔQ, but a broadcast frame has many receivers, each with its own ΔQ (some out of
  range). Rather than give every receiver the same, wrong, quality, the shaper drops them;
  robots talk unicast to the neighbour addresses the Map Manager hands them.
* IPv6: dropped (peers are IPv4; this also silences IPv6 ND/MLD multicast).
* IPv4 unicast to an address that is not a peer: dropped (no conduit, no traffic).
* ARP passes untouched (it is L2 plumbing; without it no unicast frame would leave).
* IPv4 unicast to a peer: skb priority set to the peer's HTB class through an nft map, a hash
  lookup per packet. HTB classifies by skb priority before any filter, so no tc filter list
  is scanned either.

The nfqueue backend adds a second chain, ``to_scheduler``, at priority +10 (after the egress
chain at −10 and the CONDUIT table at 0), whose one rule queues what they let through to the
user-space scheduler. This kernel has ``xt_NFQUEUE`` but not nft's own ``queue`` expression, so
the rule is xtables' target, which nft cannot write: :mod:`channel.shaper.nfnetlink` sends it.

Everything carries the comment ``rune-shaper node=<id>`` so teardown (and a human) can find it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

from channel.shaper.spec import (
    Peer,
    QuantisedDeltaQ,
    htb_burst_bytes,
    htb_quantum,
    htb_rate_of,
    netem_limit,
)

NFT_TABLE = "rune_shaper"
NFT_FAMILY = "inet"
CHAIN_PRIORITY = -10
NFT_QUEUE_CHAIN = "to_scheduler"
QUEUE_CHAIN_PRIORITY = 10
COMMENT_PREFIX = "rune-shaper"


def comment(node_id: str) -> str:
    return f"{COMMENT_PREFIX} node={node_id}"


def _check_name(value: str, what: str) -> str:
    if not value or any(c in value for c in '"\n\\;{} \t'):
        raise ValueError(f"{what} {value!r} cannot be used in an nft ruleset")
    return value


def nft_ruleset(node_id: str, ifname: str, layout: Mapping[str, Peer]) -> str:
    """The nft script that creates the table (input for ``nft -f -``)."""
    _check_name(node_id, "node id")
    _check_name(ifname, "interface name")
    tag = json.dumps(comment(node_id))
    peers = ", ".join(p.ip for p in layout.values())
    classes = ", ".join(f"{p.ip} : {p.classid >> 16:x}:{p.minor:x}" for p in layout.values())
    lines = [
        f"table {NFT_FAMILY} {NFT_TABLE} {{",
        f"  comment {tag}",
        "  set peers {",
        "    type ipv4_addr",
        *([f"    elements = {{ {peers} }}"] if layout else []),
        "  }",
        "  map peer_class {",
        "    type ipv4_addr : classid",
        *([f"    elements = {{ {classes} }}"] if layout else []),
        "  }",
        "  chain egress {",
        f"    type filter hook output priority {CHAIN_PRIORITY}; policy accept;",
        f'    oifname != "{ifname}" accept',
        f"    meta nfproto ipv6 drop comment {tag}",
        f"    fib daddr type {{ broadcast, multicast }} drop comment {tag}",
        f"    ip daddr {{ 224.0.0.0/4, 255.255.255.255 }} drop comment {tag}",
        f"    ip daddr != @peers drop comment {tag}",
        f"    meta priority set ip daddr map @peer_class comment {tag}",
        "  }",
        "}",
    ]
    return "\n".join(lines) + "\n"


def nft_delete() -> str:
    return f"delete table {NFT_FAMILY} {NFT_TABLE}\n"


def nft_queue_chain(node_id: str, ifname: str) -> str:
    """The nfqueue backend's chain (its queue rule comes over nfnetlink, appended after these).

    No bypass: if the scheduler is gone, shaped traffic stops instead of flowing unshaped,
    which a run notices instead of silently measuring the wrong network.
    """
    _check_name(ifname, "interface name")
    tag = json.dumps(comment(node_id))
    return "\n".join([
        f"add chain {NFT_FAMILY} {NFT_TABLE} {NFT_QUEUE_CHAIN} {{",
        f"  type filter hook output priority {QUEUE_CHAIN_PRIORITY}; policy accept;",
        f"  comment {tag}",
        "}",
        f'add rule {NFT_FAMILY} {NFT_TABLE} {NFT_QUEUE_CHAIN} oifname != "{ifname}" accept',
    ]) + "\n"


def tc_htb_batch(
    ifname: str, layout: Mapping[str, Peer], spec: Mapping[str, QuantisedDeltaQ], verb: str
) -> str:
    """A ``tc -batch`` file that adds or changes the HTB classes of ``spec`` (the baseline)."""
    if verb not in ("add", "change"):
        raise ValueError(f"verb must be add or change, got {verb!r}")
    lines = []
    for peer_id, q in spec.items():
        p = layout[peer_id]
        rate = htb_rate_of(q)
        burst = htb_burst_bytes(rate)
        lines.append(
            f"class {verb} dev {ifname} parent 1: classid 1:{p.minor:x} htb rate {rate}bit "
            f"ceil {rate}bit burst {burst} cburst {burst} quantum {htb_quantum(rate)}"
        )
    return "\n".join(lines) + "\n"


def tc_netem_batch(
    ifname: str, layout: Mapping[str, Peer], spec: Mapping[str, QuantisedDeltaQ], verb: str
) -> str:
    """A ``tc -batch`` file for the netem leaves of ``spec`` (the netem backend's baseline)."""
    lines = []
    for peer_id, q in spec.items():
        p = layout[peer_id]
        lines.append(
            f"qdisc {verb} dev {ifname} parent 1:{p.minor:x} handle {p.netem_handle >> 16:x}: "
            f"netem limit {netem_limit(q)} delay {q.delay_us}us {q.jitter_us}us "
            f"loss {q.loss_percent:.4f}%"
        )
    return "\n".join(lines) + "\n"
