"""A namespace lab: N network namespaces on one bridge, for kernel-tier tests and benchmarks.

Test support (``tests/support`` is on the tests' import path), not part of the product.

It stands in for N robot containers on the experiment network (each namespace has one
interface, ``exp0``, on a bridge that lives in its own namespace, so nothing touches the
host's interfaces). Every name it makes carries the lab's prefix and is recorded, and
``close()`` removes exactly those (never "everything that looks like ours").

Setup forks ``ip`` (with ``-batch`` where it can); it is test plumbing, not the step path.
"""

from __future__ import annotations

import ipaddress
import os
import subprocess
from dataclasses import dataclass, field

from channel.netns import LocalNetns

IFNAME = "exp0"


def _ip(args: list[str], batch: str | None = None) -> None:
    argv = ["ip", *args] if batch is None else ["ip", *args, "-batch", "-"]
    proc = subprocess.run(argv, input=batch, capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        raise OSError(f"{' '.join(argv)} failed: {proc.stderr.strip()[:500]}")


@dataclass
class LabNode:
    name: str
    netns: str
    ip: str
    ifname: str = IFNAME

    @property
    def netns_path(self) -> str:
        return f"/run/netns/{self.netns}"

    @property
    def ns(self) -> LocalNetns:
        """The node's namespace as the shaper takes it."""
        return LocalNetns(self.netns_path)


@dataclass
class NetnsLab:
    """``with NetnsLab(prefix, n) as lab:`` → ``lab.nodes`` (node names n0, n1, …)."""

    prefix: str
    size: int
    subnet: str = "10.77.0.0/16"
    nodes: list[LabNode] = field(default_factory=list)
    made: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if len(self.prefix) > 8 or not self.prefix.isalnum():
            raise ValueError(f"lab prefix must be ≤ 8 alphanumerics, got {self.prefix!r}")
        net = ipaddress.IPv4Network(self.subnet)
        if self.size < 1 or self.size + 2 > net.num_addresses:
            raise ValueError(f"{self.size} nodes do not fit {self.subnet}")
        hosts = net.hosts()
        self.nodes = [
            LabNode(f"n{i}", f"{self.prefix}-n{i}", str(next(hosts))) for i in range(self.size)
        ]
        self.prefixlen = net.prefixlen

    @property
    def bridge_netns(self) -> str:
        return f"{self.prefix}-br"

    @property
    def broadcast(self) -> str:
        return str(ipaddress.IPv4Network(self.subnet).broadcast_address)

    def __enter__(self) -> NetnsLab:
        try:
            self.build()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def build(self) -> None:
        names = [self.bridge_netns, *(n.netns for n in self.nodes)]
        for name in names:
            _ip(["netns", "add", name])
            self.made.append(name)
        br = self.bridge_netns
        links = ["link add br0 type bridge", "link set br0 up", "link set lo up"]
        for i, node in enumerate(self.nodes):
            links.append(f"link add h{i} type veth peer name {IFNAME} netns {node.netns}")
            links.append(f"link set h{i} master br0 up")
        _ip(["-n", br], "\n".join(links) + "\n")
        for node in self.nodes:
            setup = [
                f"addr add {node.ip}/{self.prefixlen} brd + dev {IFNAME}",
                f"link set {IFNAME} up",
                "link set lo up",
            ]
            _ip(["-n", node.netns], "\n".join(setup) + "\n")

    def close(self) -> None:
        errors = []
        for name in reversed(self.made):
            if os.path.exists(f"/run/netns/{name}"):
                try:
                    _ip(["netns", "delete", name])
                except OSError as err:
                    errors.append(str(err))
        self.made.clear()
        if errors:
            raise OSError("; ".join(errors))
