"""CONDUITs on the management network: a space may send only where a conduit lets it.

On the experiment network the shaper already passes nothing to a non-peer (its peers are the
conduit's). The management network is unshaped, so each space's netns gets one nft table that,
on egress, accepts: loopback; the experiment interface (the shaper's own table decides there);
the barrier endpoint (the master, or on another host its node's agent); replies of connections
the other side opened; and, on the management interface, the spaces a CONDUIT(this, other)
names (none for a free-running space: its programs' traffic goes over the experiment network,
shaped) and, for a robot, the Map Manager's position endpoint and gpsd (where it is: a
free-running space's only source of it). Everything else is dropped, whatever interface it
would leave by (an overlay network gives a container one more, towards its node). The table is
written from outside the netns at bring-up (the space holds no capability); it goes when the
container goes.

A forwarding robot (``network.forwarding``) holds ``CAP_NET_ADMIN`` in its namespace and could
flush that table, so its CONDUITs are also kept where it cannot reach: a ``bridge`` table on
the management network's bridge (``bridge_guard``), on the host, which lets the frames its
port sends through only to its CONDUIT peers (and ARP). This kernel has no connection
tracking in the bridge family, so a reply to a space its CONDUITs do not name is dropped there
too: give such a robot the CONDUIT both ways. The master removes it as
the run ends, and ``rune down`` any a crashed master left (``remove_orphan_guards``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable

from channel.netns import Netns, NetnsError

NFT_TABLE = "rune_conduits"
GUARD_PREFIX = "rune_guard_"


def management_ruleset(space: str, ifname: str, master_ip: str, allowed: Iterable[str],
                       experiment_ifname: str | None = None,
                       services: Iterable[tuple[str, int]] = ()) -> str:
    """``nft -f -`` input: egress only to the barrier endpoint, the conduit peers and the
    testbed's ``services`` (address, TCP port: the Map Manager's position endpoints)."""
    ips = sorted(set(allowed))
    to_services = [f'    oifname "{ifname}" ip daddr {ip} tcp dport {port} accept'
                   for ip, port in sorted(set(services))]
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
        *to_services,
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


def guard_table(port: str) -> str:
    name = GUARD_PREFIX + port.replace("-", "_")
    if not all(c.isalnum() or c == "_" for c in name):
        raise ValueError(f"bridge port {port!r} cannot name an nft table")
    return name


def bridge_guard(space: str, port: str, allowed: Iterable[str]) -> str:
    """``nft -f -`` input for the host: frames from ``port`` (a forwarding robot's management
    veth, on the bridge) go only to its CONDUIT peers. Frames to the master are not bridged
    (the bridge delivers them to the host), so they are not this table's."""
    ips = sorted(set(allowed))
    tag = json.dumps(f"rune-conduits space={space} port={port}")
    elements = [f"    elements = {{ {', '.join(ips)} }}"] if ips else []
    return "\n".join([
        f"table bridge {guard_table(port)} {{",
        f"  comment {tag}",
        "  set conduit_peers {",
        "    type ipv4_addr",
        *elements,
        "  }",
        "  chain forward {",
        "    type filter hook forward priority -200; policy accept;",
        f'    iifname != "{port}" accept',
        "    ether type arp accept",
        "    ip daddr @conduit_peers accept",
        f"    drop comment {tag}",
        "  }",
        "}",
        "",
    ])


def remove_guard(host: Netns, port: str) -> None:
    host.run(["nft", "delete", "table", "bridge", guard_table(port)], None, False)


def remove_orphan_guards(host: Netns, every: bool = False) -> list[str]:
    """The guards whose port has gone (its container removed; ``every``: all); their names."""
    listed = host.run(["nft", "list", "tables", "bridge"], None, False).stdout
    removed = []
    for line in listed.splitlines():
        name = line.split()[-1] if line.split() else ""
        if not name.startswith(GUARD_PREFIX):
            continue
        text = host.run(["nft", "list", "table", "bridge", name], None, False).stdout
        port = text.partition(" port=")[2].partition('"')[0]
        if not every and port:
            try:
                host.ifindex(port)
                continue  # its robot still runs
            except NetnsError:
                pass
        host.run(["nft", "delete", "table", "bridge", name], None, False)
        removed.append(name)
    return removed
