"""Address blocks of an experiment's networks: its own, picked from a pool, never the engine's.

Each experiment gets one block per network (management, experiment) instead of whatever the
engine's default pools hand out. Two reasons:

* a network the engine cannot remove (its endpoint count drifted, moby/moby#42119) keeps its
  block; with the engine's pools a few such networks exhaust them and every later run fails
  with "could not find an available, non-overlapping IPv4 address pool". Here the next run
  simply takes another block;
* the multi-host overlays need explicit subnets anyway, and the master picks the addresses.

The pick is deterministic (a start derived from the experiment id, then the next free block),
skips every block that overlaps a subnet in use (the engine's networks, the host's routes), and
is pure: the caller says what is in use.
"""

from __future__ import annotations

import ipaddress
import zlib
from collections.abc import Iterable
from ipaddress import IPv4Network
from pathlib import Path

#: Where experiment networks take their blocks from (RFC 1918, clear of Docker's own default
#: pools 172.17–31.0.0/16 and 192.168.0.0/16).
DEFAULT_POOL = IPv4Network("10.128.0.0/9")
#: One block per network: /21 holds 2,046 addresses, room for the definition file's largest
#: experiment (1,024 spaces) twice over.
BLOCK_PREFIX = 21


class NoFreeSubnet(RuntimeError):
    """Every block of the pool overlaps something in use."""


class SubnetInUse(RuntimeError):
    """The engine refused a block: something took it after we looked (another master)."""


def pick_subnets(experiment_id: str, count: int, used: Iterable[IPv4Network],
                 pool: IPv4Network = DEFAULT_POOL,
                 prefix: int = BLOCK_PREFIX) -> list[IPv4Network]:
    """``count`` free blocks of ``pool`` for one experiment, the same ones for the same inputs."""
    taken = [n for n in used if n.prefixlen > 0]  # a default route overlaps everything
    blocks = list(pool.subnets(new_prefix=prefix))
    start = zlib.crc32(experiment_id.encode()) % len(blocks)
    chosen: list[IPv4Network] = []
    for i in range(len(blocks)):
        block = blocks[(start + i) % len(blocks)]
        if not any(block.overlaps(t) for t in taken):
            chosen.append(block)
            taken.append(block)
            if len(chosen) == count:
                return chosen
    raise NoFreeSubnet(f"no free /{prefix} left in {pool} for experiment {experiment_id} "
                       f"({len(taken)} subnets in use); remove stale networks (`make down`)")


def gateway_of(subnet: IPv4Network) -> str:
    """The first address of a block: the host's (the master's) side of a bridge network."""
    return str(next(subnet.hosts()))


def host_routes(path: Path = Path("/proc/net/route")) -> list[IPv4Network]:
    """The IPv4 destinations of this host's routing table (``/proc/net/route``)."""
    routes = []
    try:
        lines = path.read_text().splitlines()[1:]
    except OSError:
        return routes
    for line in lines:
        fields = line.split()
        if len(fields) < 8:
            continue
        dest = ipaddress.IPv4Address(int(fields[1], 16).to_bytes(4, "little"))
        mask = ipaddress.IPv4Address(int(fields[7], 16).to_bytes(4, "little"))
        routes.append(IPv4Network(f"{dest}/{mask}", strict=False))
    return routes
