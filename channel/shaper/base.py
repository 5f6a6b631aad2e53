"""The shaper interface and the kernel plumbing both real backends share.

A shaper programs the egress of each robot's experiment interface, inside the robot's network
namespace, from that robot's row of ΔQ. The robot container stays unprivileged: the master
(root, on the host) calls the shaper with the container's netns (``/proc/<pid>/ns/net``, the
pid from ``docker inspect``) and interface name; the shaper enters the netns itself.

Per sender the kernel side is: an nft table (``rules.py``: drops broadcast/multicast, IPv6
and non-peers, sets skb priority = the peer's HTB class), a root HTB qdisc on the interface
and one HTB class per peer (rate = ceil = bandwidth). Backends add what the pair's delay,
jitter and loss need (a netem leaf, or the user-space scheduler). Attach leaves every pair
CUT until the first ``apply``: a pair nobody has computed ΔQ for passes nothing.

Side effects go through two injected choke points (STYLE item 6): ``rtnl_open(netns_path)``
for netlink sockets (kept open per namespace; nothing forks per step) and ``run(netns, argv,
input, check)`` for the few commands run at attach/detach (nft, iptables).
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from channel.deltaq import DeltaQ
from channel.shaper import rules
from channel.shaper.netlink import (
    NetlinkError,
    Request,
    RtnlSocket,
    htb_class,
    htb_qdisc_add,
    ifindex_in,
    root_qdisc_delete,
)
from channel.shaper.spec import (
    CUT,
    MIN_RATE_BPS,
    Peer,
    QuantisedDeltaQ,
    changed,
    htb_burst_bytes,
    htb_quantum,
    layout_peers,
    shaping_spec,
)


class ShaperError(RuntimeError):
    """Shaping failed; the message names the node, the netns and what was refused."""


@runtime_checkable
class Shaper(Protocol):
    """What the master drives: attach once per robot, apply every step, detach at the end."""

    name: str

    def attach(
        self, node_id: str, netns: str | int, ifname: str, peers: Mapping[str, str]
    ) -> None: ...

    def apply(self, node_id: str, row: Mapping[str, DeltaQ]) -> int: ...

    def flush(self, timeout_s: float = 1.0) -> None: ...

    def detach(self, node_id: str) -> None: ...

    def close(self) -> None: ...


def netns_path(netns: str | int) -> str:
    """A netns given as a path, or as a pid whose netns to use (``/proc/<pid>/ns/net``)."""
    if isinstance(netns, int):
        if netns <= 0:
            raise ValueError(f"not a pid: {netns}")
        return f"/proc/{netns}/ns/net"
    return netns


Runner = Callable[[str, Sequence[str], str | None, bool], subprocess.CompletedProcess[str]]
RtnlOpen = Callable[[str], RtnlSocket]
IfIndex = Callable[[str, str], int]


def run_in_netns(
    netns: str, argv: Sequence[str], input: str | None = None, check: bool = True
) -> subprocess.CompletedProcess[str]:
    """Run a command inside a netns (attach/detach only; never in the per-step path)."""
    proc = subprocess.run(
        ["nsenter", f"--net={netns}", *argv],
        input=input,
        capture_output=True,
        text=True,
        timeout=30,
    )
    if check and proc.returncode != 0:
        raise ShaperError(f"{' '.join(argv)} in {netns} failed: {proc.stderr.strip()}")
    return proc


@dataclass
class Attachment:
    """One sender: where it lives, its peers, and the ΔQ last applied to each."""

    node_id: str
    netns: str
    ifname: str
    ifindex: int
    layout: dict[str, Peer]
    rtnl: RtnlSocket
    applied: dict[str, QuantisedDeltaQ] = field(default_factory=dict)
    htb_rate: dict[str, int] = field(default_factory=dict)
    undo: list[Callable[[], None]] = field(default_factory=list)

    def where(self) -> str:
        return f"node {self.node_id} ({self.ifname} in {self.netns})"


class KernelShaper:
    """Shared attach/apply/detach; subclasses fill in ``_setup`` and ``_program``."""

    name = "kernel"

    def __init__(
        self,
        run: Runner = run_in_netns,
        rtnl_open: RtnlOpen = RtnlSocket.open,
        ifindex: IfIndex = ifindex_in,
    ) -> None:
        self._run = run
        self._rtnl_open = rtnl_open
        self._ifindex = ifindex
        self._nodes: dict[str, Attachment] = {}

    def attach(self, node_id: str, netns: str | int, ifname: str, peers: Mapping[str, str]) -> None:
        if node_id in self._nodes:
            raise ShaperError(f"node {node_id} is already attached")
        path = netns_path(netns)
        try:
            layout = layout_peers(peers)
            rtnl = self._rtnl_open(path)
        except (OSError, ValueError) as err:
            raise ShaperError(f"node {node_id}: {err}") from err
        try:
            ifindex = self._ifindex(path, ifname)
        except OSError as err:
            rtnl.close()
            raise ShaperError(f"node {node_id}: {err}") from err
        att = Attachment(node_id, path, ifname, ifindex, layout, rtnl)
        try:
            self._build(att)
        except Exception:
            self._teardown(att)
            raise
        self._nodes[node_id] = att

    def _build(self, att: Attachment) -> None:
        att.undo.append(lambda: self._close_socket(att))
        self._run(
            att.netns,
            ["nft", "-f", "-"],
            rules.nft_ruleset(att.node_id, att.ifname, att.layout),
            True,
        )
        att.undo.append(lambda: self._delete_nft(att))
        self._transact(att, [Request(htb_qdisc_add(att.ifindex), "add root htb qdisc")])
        att.undo.append(lambda: self._delete_root(att))
        classes = [
            Request(
                htb_class(att.ifindex, p.classid, MIN_RATE_BPS, htb_burst_bytes(MIN_RATE_BPS),
                          htb_quantum(MIN_RATE_BPS), create=True),
                f"add htb class 1:{p.minor:x} (peer {p.peer_id})",
            )
            for p in att.layout.values()
        ]  # fmt: skip
        self._transact(att, classes)
        att.htb_rate = dict.fromkeys(att.layout, MIN_RATE_BPS)
        self._setup(att)
        att.applied = dict.fromkeys(att.layout, CUT)

    def _setup(self, att: Attachment) -> None:
        """Backend part of attach: make every pair CUT (override)."""
        raise NotImplementedError

    def _program(self, att: Attachment, delta: Mapping[str, QuantisedDeltaQ]) -> None:
        """Backend part of apply: put ``delta`` (only changed pairs) into effect (override)."""
        raise NotImplementedError

    def apply(self, node_id: str, row: Mapping[str, DeltaQ]) -> int:
        att = self._node(node_id)
        try:
            wanted = shaping_spec(row, att.layout)
        except (KeyError, ValueError) as err:
            raise ShaperError(f"{att.where()}: {err}") from err
        delta = changed(att.applied, wanted)
        if delta:
            self._program(att, delta)
            att.applied.update(delta)
        return len(delta)

    def flush(self, timeout_s: float = 1.0) -> None:
        """Every ``apply`` so far is in effect when this returns (kernel backends: already)."""

    def detach(self, node_id: str) -> None:
        att = self._nodes.pop(node_id, None)
        if att is None:
            raise ShaperError(f"node {node_id} is not attached")
        self._teardown(att)

    def close(self) -> None:
        errors = []
        for node_id in list(self._nodes):
            try:
                self.detach(node_id)
            except ShaperError as err:
                errors.append(str(err))
        if errors:
            raise ShaperError("; ".join(errors))

    def attached(self) -> list[str]:
        return list(self._nodes)

    def _node(self, node_id: str) -> Attachment:
        try:
            return self._nodes[node_id]
        except KeyError:
            raise ShaperError(f"node {node_id} is not attached") from None

    def _transact(self, att: Attachment, requests: Sequence[Request]) -> None:
        try:
            att.rtnl.transact(requests)
        except OSError as err:
            raise ShaperError(f"{att.where()}: {err}") from err

    def _teardown(self, att: Attachment) -> None:
        """Undo what attach made, newest first; report every failure, not only the first."""
        errors = []
        for undo in reversed(att.undo):
            try:
                undo()
            except (OSError, ShaperError) as err:
                errors.append(str(err))
        att.undo.clear()
        if errors:
            raise ShaperError(f"{att.where()}: teardown incomplete: {'; '.join(errors)}")

    def _delete_root(self, att: Attachment) -> None:
        req = Request(root_qdisc_delete(att.ifindex), "delete root qdisc")
        try:
            att.rtnl.transact([req], ignore=frozenset({2, 19, 22}))  # gone already
        except NetlinkError as err:
            raise ShaperError(f"{att.where()}: {err}") from err

    def _delete_nft(self, att: Attachment) -> None:
        if os.path.exists(att.netns):
            self._run(att.netns, ["nft", "-f", "-"], rules.nft_delete(), True)

    @staticmethod
    def _close_socket(att: Attachment) -> None:
        att.rtnl.close()
