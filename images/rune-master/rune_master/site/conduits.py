"""CONDUITs on the management network: a space may send only where a conduit lets it.

On the experiment network the shaper already passes nothing to a non-peer (its peers are the
conduit's). The management network is unshaped, so each space's netns gets one nft table that,
on egress, accepts: loopback; the experiment interface (the shaper's own table decides there);
the barrier endpoint (the master, or on another host its node's agent); replies of connections
the other side opened; and, on the management interface, the spaces a CONDUIT(this, other)
names. Everything else is dropped, whatever interface it would leave by (an overlay network
gives a container one more, towards its node). The table is written from outside the netns at
bring-up (the space holds no capability); it goes when the container goes.
"""

from __future__ import annotations

import json
from collections.abc import Iterable

from channel.netns import Netns, NetnsError

NFT_TABLE = "rune_conduits"


def management_ruleset(space: str, ifname: str, master_ip: str, allowed: Iterable[str],
                       experiment_ifname: str | None = None) -> str:
    """``nft -f -`` input: egress only to the barrier endpoint and the conduit peers."""
    ips = sorted(set(allowed))
    tag = json.dumps(f"rune-conduits space={space}")
    elements = [f"    elements = {{ {', '.join(ips)} }}"] if ips else []
    experiment = [f'    oifname "{experiment_ifname}" accept'] if experiment_ifname else []
    return "\n".join([
        f"table inet {NFT_TABLE} {{",
        f"  comment {tag}",
        "  set conduit_peers {",
        "    type ipv4_addr",
        *elements,
        "  }",
        "  chain egress {",
        "    type filter hook output priority 0; policy accept;",
        '    oifname "lo" accept',
        *experiment,
        f"    ip daddr {master_ip} accept",
        "    ct state established,related accept",
        f'    oifname "{ifname}" ip daddr @conduit_peers accept',
        f"    drop comment {tag}",
        "  }",
        "}",
        "",
    ])


def enforce(netns: Netns, ruleset: str) -> None:
    """Load the ruleset in a space's namespace (bring-up only, never per step)."""
    try:
        netns.run(["nft", "-f", "-"], ruleset)
    except NetnsError as err:
        raise RuntimeError(f"conduit rules refused: {err}") from err
