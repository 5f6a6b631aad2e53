"""The shaper interface and the kernel plumbing both real backends share.

A shaper programs the egress of each robot's experiment interface, inside the robot's network
namespace, from that robot's row of ΔQ. The robot container stays unprivileged: the master
(root, on the host), or a node's agent, calls the shaper with the container's namespace
(:class:`channel.netns.Netns`) and interface name; the shaper works in it from outside.

Per sender the kernel side is: an nft table (``rules.py``: drops broadcast/multicast, IPv6
and non-peers, sets skb priority = the peer's HTB class), a root HTB qdisc on the interface
and one HTB class per peer (rate = ceil = bandwidth). Backends add what the pair's delay,
jitter and loss need (a netem leaf, or the user-space scheduler). Attach leaves every pair
CUT until the first ``apply``: a pair nobody has computed ΔQ for passes nothing. Attach also
makes room for every pair in the host's ARP table, which all namespaces share (``neighbours.py``).

Every side effect in a namespace goes through its :class:`~channel.netns.Netns`: netlink
sockets (kept open per namespace; nothing forks per step) and the few commands run at attach
and teardown (nft, iptables). Tests hand in a fake one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from channel.deltaq import DeltaQ, DeltaQMatrix
from channel.netns import Netns, NetnsError
from channel.shaper import rules
from channel.shaper.batch import as_row, from_row, quantise_arrays
from channel.shaper.changes import LinkChanges
from channel.shaper.neighbours import NeighbourTable
from channel.shaper.netlink import (
    NetlinkError,
    Request,
    htb_class,
    htb_qdisc_add,
    ready_now,
    root_qdisc_delete,
)
from channel.shaper.spec import (
    MIN_RATE_BPS,
    QuantisedDeltaQ,
    htb_burst_bytes,
    htb_quantum,
    layout_peers,
    shaping_spec,
)
from channel.shaper.step import Attachment, Changes, Describe, MatrixPlan, plan_matrix


class ShaperError(RuntimeError):
    """Shaping failed; the message names the node, the netns and what was refused."""


@runtime_checkable
class Shaper(Protocol):
    """What the master drives: attach once per robot, apply every step, detach at the end."""

    name: str

    def attach(self, node_id: str, netns: Netns, ifname: str, peers: Mapping[str, str]) -> None:
        """Take over ``ifname``'s egress in ``netns``; ``peers`` maps peer id → its IPv4."""
        ...

    def apply(self, node_id: str, row: Mapping[str, DeltaQ]) -> int:
        """One sender's row (peers not named keep theirs); returns the pairs changed."""
        ...

    def apply_matrix(self, matrix: DeltaQMatrix) -> int:
        """A whole step for every attached sender; returns the pairs changed."""
        ...

    def flush(self, timeout_s: float = 1.0) -> None:
        """Every apply so far is in effect when this returns."""
        ...

    def detach(self, node_id: str) -> None: ...

    def close(self, namespaces_going: bool = False) -> None:
        """Undo everything; ShaperError lists what could not be undone. ``namespaces_going``:
        every namespace is about to go with its container, and what was made inside it with
        it, so only this side (sockets, processes) is undone."""
        ...


def quantise_step(matrix: DeltaQMatrix) -> np.ndarray:
    """Every pair of a step, quantised (n × n × ``batch.FIELDS``); a bad value names itself."""
    try:
        return quantise_arrays(matrix.loss, matrix.delay_ms, matrix.jitter_ms,
                               matrix.bandwidth_bps, matrix.linked)
    except ValueError as err:
        raise ShaperError(f"ΔQ matrix over {len(matrix.nodes)} nodes: {err}") from err


class KernelShaper:
    """Shared attach/apply/detach; subclasses fill in ``_setup`` and ``_program``."""

    name = "kernel"

    def __init__(self, neighbours: NeighbourTable | None = None) -> None:
        self._neighbours = NeighbourTable() if neighbours is None else neighbours
        self._nodes: dict[str, Attachment] = {}
        self._generation = 0
        self._plan: MatrixPlan | None = None
        # What each step changes, over the links only (changes.py). ``_primed``: what it kept
        # of the last step is what is applied to every attached pair (a detach keeps that true;
        # an attach, a one-row apply or a refused step do not).
        self._changes = LinkChanges()
        self._primed = False

    def attach(self, node_id: str, netns: Netns, ifname: str, peers: Mapping[str, str]) -> None:
        if node_id in self._nodes:
            raise ShaperError(f"node {node_id} is already attached")
        try:
            layout = layout_peers(peers)
            # one ARP entry per pair, in a table all namespaces share (neighbours.py)
            self._neighbours.ensure(len(layout) + sum(len(a.layout) for a in self._nodes.values()))
            rtnl = netns.rtnl()
        except (OSError, ValueError, NetnsError) as err:
            raise ShaperError(f"node {node_id}: {err}") from err
        try:
            ifindex = netns.ifindex(ifname)
        except (OSError, NetnsError) as err:
            rtnl.close()
            raise ShaperError(f"node {node_id}: {err}") from err
        att = Attachment(node_id, netns, ifname, ifindex, layout, rtnl)
        try:
            self._build(att)
        except Exception:
            self._teardown(att)
            raise
        self._nodes[node_id] = att
        self._generation += 1
        self._primed = False  # its pairs start CUT, whatever the last step gave them

    def _build(self, att: Attachment) -> None:
        att.undo.append(lambda: self._close_socket(att))
        self._run(att, ["nft", "-f", "-"], rules.nft_ruleset(att.node_id, att.ifname, att.layout))
        att.undo_in_netns.append(lambda: self._delete_nft(att))
        self._transact(att, [Request(htb_qdisc_add(att.ifindex), "add root htb qdisc")])
        att.undo_in_netns.append(lambda: self._delete_root(att))
        classes = [
            Request(
                htb_class(att.ifindex, p.classid, MIN_RATE_BPS, htb_burst_bytes(MIN_RATE_BPS),
                          htb_quantum(MIN_RATE_BPS), create=True),
                f"add htb class 1:{p.minor:x} (peer {p.peer_id})",
            )
            for p in att.layout.values()
        ]  # fmt: skip
        self._transact(att, classes)
        self._setup(att)

    def _setup(self, att: Attachment) -> None:
        """Backend part of attach: make every pair CUT (override)."""
        raise NotImplementedError

    def _program(self, changes: Changes) -> None:
        """Backend part of apply: put the changed rows into effect (override)."""
        raise NotImplementedError

    def _check_alive(self) -> None:
        """Raise ShaperError if a part the backend needs every step has gone (override)."""

    def apply(self, node_id: str, row: Mapping[str, DeltaQ]) -> int:
        """Apply one sender's row (peers not named keep their ΔQ); returns pairs changed."""
        self._check_alive()
        att = self._node(node_id)
        try:
            wanted = shaping_spec(row, att.layout)
        except (KeyError, ValueError) as err:
            raise ShaperError(f"{att.where()}: {err}") from err
        idx = np.fromiter((att.index[p] for p in wanted), dtype=np.int64, count=len(wanted))
        q = np.array([as_row(v) for v in wanted.values()], dtype=np.int64).reshape(-1, 5)
        mask = (q != att.applied[idx]).any(axis=1)
        changes = Changes([att], np.zeros(int(mask.sum()), dtype=np.int64), idx[mask], q[mask])
        self._primed = False  # the next step compares every pair again
        return self._put(changes)

    def apply_matrix(self, matrix: DeltaQMatrix) -> int:
        """Apply a whole step, every attached sender's row of ``matrix`` at once.

        The master's fast path (the ΔQ model's own arrays, no DeltaQ objects): the step's
        quantised changes, found over its links (``changes.LinkChanges``; a whole comparison of
        every pair on the first step and after an attach or a one-row apply), then one batch
        per sender with changes.
        Rows of nodes that are not attached are ignored; an attached sender's peer missing from
        ``matrix.nodes`` is an error.
        """
        self._check_alive()
        key = matrix.nodes
        plan = self._plan
        if plan is None or plan.nodes != key or plan.generation != self._generation:
            try:
                plan = self._plan = plan_matrix(key, self._nodes, self._generation)
            except KeyError as err:
                raise ShaperError(str(err.args[0])) from err
        primed = self._primed and self._changes.nodes == key
        self._primed = False
        if primed:  # only the pairs linked now or at the last step can have changed
            try:
                flats, rows = self._changes.step(matrix)
            except ValueError as err:
                raise ShaperError(f"ΔQ matrix over {len(key)} nodes: {err}") from err
            pos = plan.positions(flats)
            pos, rows = pos[pos >= 0], rows[pos >= 0]
            order = np.argsort(pos, kind="stable")  # Changes wants its senders ascending
            pos, rows = pos[order], rows[order]
            changes = Changes(plan.atts, plan.owner[pos], plan.peer[pos], rows)
        else:  # the first step, or after an attach or a one-row apply: every pair, as applied
            new = quantise_step(matrix)[plan.rows, plan.cols]
            old = np.concatenate([a.applied for a in plan.atts]) if plan.atts else new
            changed = np.flatnonzero((new != old).any(axis=1))
            changes = Changes(plan.atts, plan.owner[changed], plan.peer[changed], new[changed])
            self._changes = LinkChanges()
            self._changes.step(matrix)
        count = self._put(changes)
        self._primed = True  # not reached if the kernel refused: the next step starts afresh
        return count

    def _put(self, changes: Changes) -> int:
        if len(changes):
            self._program(changes)
            changes.commit()
        return len(changes)

    def applied(self, node_id: str) -> dict[str, QuantisedDeltaQ]:
        """The quantised ΔQ in effect for every peer of one sender."""
        att = self._node(node_id)
        return {p: from_row(att.applied[i]) for i, p in enumerate(att.peer_ids)}

    def flush(self, timeout_s: float = 1.0) -> None:
        """Every ``apply`` so far is in effect when this returns (kernel backends: already)."""

    def detach(self, node_id: str, namespace_going: bool = False) -> None:
        att = self._nodes.pop(node_id, None)
        if att is None:
            raise ShaperError(f"node {node_id} is not attached")
        self._generation += 1
        self._teardown(att, namespace_going)

    def close(self, namespaces_going: bool = False) -> None:
        errors = []
        for node_id in list(self._nodes):
            try:
                self.detach(node_id, namespaces_going)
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

    def _send_batches(self, batches: Sequence[tuple[Attachment, bytes, Describe]]) -> None:
        """The per-step path: one sendmsg per sender, then ONE select over all their sockets
        to find any refusal (success costs no read); errors name the sender and the peer."""
        for att, payload, _ in batches:
            try:
                att.rtnl.send_batch(payload)
            except OSError as err:
                raise ShaperError(f"{att.where()}: {err}") from err
        by_fd = {att.rtnl.fileno(): (att, describe) for att, _, describe in batches}
        for fd in ready_now(list(by_fd)):
            att, describe = by_fd[fd]
            try:
                att.rtnl.drain_errors(describe)
            except OSError as err:
                raise ShaperError(f"{att.where()}: {err}") from err

    def _teardown(self, att: Attachment, namespace_going: bool = False) -> None:
        """Undo what attach made, newest first, in the namespace (unless it is going) and
        then on this side; report every failure, not only the first."""
        errors = []
        inside = [] if namespace_going else list(reversed(att.undo_in_netns))
        for undo in [*inside, *reversed(att.undo)]:
            try:
                undo()
            except (OSError, ShaperError) as err:
                errors.append(str(err))
        att.undo.clear()
        att.undo_in_netns.clear()
        if errors:
            raise ShaperError(f"{att.where()}: teardown incomplete: {'; '.join(errors)}")

    def _delete_root(self, att: Attachment) -> None:
        req = Request(root_qdisc_delete(att.ifindex), "delete root qdisc")
        try:
            att.rtnl.transact([req], ignore=frozenset({2, 19, 22}))  # gone already
        except NetlinkError as err:
            raise ShaperError(f"{att.where()}: {err}") from err

    def _delete_nft(self, att: Attachment) -> None:
        self._undo_in_netns(att, ["nft", "-f", "-"], rules.nft_delete())

    @staticmethod
    def _run(att: Attachment, argv: Sequence[str], input: str | None = None) -> str:
        """A command in the sender's namespace (attach only); its output."""
        try:
            return att.netns.run(argv, input, True).stdout
        except NetnsError as err:
            raise ShaperError(f"node {att.node_id}: {err}") from err

    def _undo_in_netns(self, att: Attachment, argv: Sequence[str],
                       input: str | None = None) -> str | None:
        """A teardown command in the sender's namespace; None when the namespace has gone
        (before or while it ran: the container's process exits as its space stops), for what
        we made there goes with it."""
        if not att.netns.in_place():
            return None
        try:
            return self._run(att, argv, input)
        except ShaperError:
            if att.netns.in_place():
                raise
            return None

    @staticmethod
    def _close_socket(att: Attachment) -> None:
        att.rtnl.close()
