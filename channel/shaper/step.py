"""The state of each attached sender, and one step's changes across many senders.

:class:`Attachment` is one sender as the shaper keeps it: where it lives, its peers' layout,
and the ΔQ last applied to each peer. Both apply paths end in a :class:`Changes`: ``apply``
(one sender, a mapping) and ``apply_matrix`` (every sender, the ΔQ model's arrays), as flat
arrays grouped by sender. Backends receive it and pack one netlink batch per sender that has
changes (and, for the nfqueue backend, one scheduler message for the whole step), so the per-step
cost is a few numpy operations plus one ``sendmsg`` per changed sender; the HTB part of that
batch is the same for both backends (:class:`HtbMoves`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from channel.netns import Netns
from channel.shaper.batch import CUT_ROW, HTB_CLASS, htb_class_batch
from channel.shaper.netlink import BATCH_SEQ_BASE
from channel.shaper.spec import MIN_RATE_BPS, Peer

if TYPE_CHECKING:
    from channel.shaper.netlink import RtnlSocket


@dataclass
class Attachment:
    """One sender: where it lives, its peers, and the ΔQ last applied to each.

    Per-peer state is kept in arrays in layout order (peer ``i`` has class minor ``i + 1``):
    ``applied`` holds quantised rows (``batch.FIELDS``), ``htb_rate`` the rate its HTB class
    has now; ``classids`` and ``netem_handles`` are the layout's (``spec.Peer``), the one place
    they are derived.
    """

    node_id: str
    netns: Netns
    ifname: str
    ifindex: int
    layout: dict[str, Peer]
    rtnl: RtnlSocket
    #: what attach made, to undo newest first: on this side (sockets, scheduler slots) ...
    undo: list[Callable[[], None]] = field(default_factory=list)
    #: ... and inside the namespace (tables, qdiscs, rules), which goes with the namespace
    undo_in_netns: list[Callable[[], None]] = field(default_factory=list)

    def __post_init__(self) -> None:
        peers = list(self.layout.values())
        self.peer_ids = [p.peer_id for p in peers]
        self.index = {p: i for i, p in enumerate(self.peer_ids)}
        self.classids = np.array([p.classid for p in peers], dtype=np.int64)
        self.netem_handles = np.array([p.netem_handle for p in peers], dtype=np.int64)
        self.ips = np.array([p.ip_packed for p in peers], dtype="S4")
        self.applied = np.tile(CUT_ROW, (len(peers), 1))
        self.htb_rate = np.full(len(peers), MIN_RATE_BPS, dtype=np.int64)

    def where(self) -> str:
        return f"node {self.node_id} ({self.ifname} in {self.netns.path})"


@dataclass
class MatrixPlan:
    """Where each attached sender's peers sit in a matrix over ``nodes`` (cached per step)."""

    nodes: tuple[str, ...]
    generation: int
    atts: list[Attachment]
    rows: np.ndarray  # flat pair → sender row in the matrix
    cols: np.ndarray  # flat pair → receiver column
    owner: np.ndarray  # flat pair → index into atts
    peer: np.ndarray  # flat pair → peer index within its sender

    def __post_init__(self) -> None:
        keys = self.rows * len(self.nodes) + self.cols
        self._order = np.argsort(keys, kind="stable")
        self._keys = keys[self._order]

    def positions(self, flats: np.ndarray) -> np.ndarray:
        """Each matrix pair's place in the plan (flat index i·n + j), -1 where no attached
        sender has it; in time that grows with ``flats``, not with the plan."""
        if not len(self._keys):
            return np.full(len(flats), -1, dtype=np.int64)
        at = np.minimum(np.searchsorted(self._keys, flats), len(self._keys) - 1)
        return np.where(self._keys[at] == flats, self._order[at], -1)


def plan_matrix(
    nodes: tuple[str, ...], attached: dict[str, Attachment], generation: int
) -> MatrixPlan:
    """Flatten the pairs of every attached sender named in ``nodes``."""
    position = {n: j for j, n in enumerate(nodes)}
    atts = [attached[n] for n in nodes if n in attached]
    rows, cols, owner, peer = [], [], [], []
    for k, att in enumerate(atts):
        missing = [p for p in att.peer_ids if p not in position]
        if missing:
            raise KeyError(f"{att.where()}: peers missing from the matrix: {missing[:5]}")
        count = len(att.peer_ids)
        rows.append(np.full(count, position[att.node_id]))
        cols.append(np.array([position[p] for p in att.peer_ids], dtype=np.int64))
        owner.append(np.full(count, k))
        peer.append(np.arange(count))
    flat = [
        np.concatenate(a) if a else np.zeros(0, dtype=np.int64) for a in (rows, cols, owner, peer)
    ]
    return MatrixPlan(nodes, generation, atts, *flat)


@dataclass
class Changes:
    """Changed pairs: ``owner`` (index into ``atts``, ascending), ``peer``, quantised ``rows``."""

    atts: Sequence[Attachment]
    owner: np.ndarray
    peer: np.ndarray
    rows: np.ndarray

    def __len__(self) -> int:
        return len(self.owner)

    def gather(self, per_att: Sequence[np.ndarray]) -> np.ndarray:
        """Pick each change's entry out of a per-sender array (e.g. ``att.htb_rate``)."""
        if len(self.atts) == 1:
            return per_att[0][self.peer]
        offsets = np.cumsum([0, *(len(a) for a in per_att[:-1])])
        return np.concatenate(per_att)[offsets[self.owner] + self.peer]

    def bounds(self, owner: np.ndarray | None = None) -> np.ndarray:
        """Start of each sender's run in ``owner`` (default: all changes); len(atts) + 1."""
        return np.searchsorted(
            self.owner if owner is None else owner, np.arange(len(self.atts) + 1)
        )

    def groups(self) -> Iterator[tuple[int, slice]]:
        edges = self.bounds()
        for k in np.flatnonzero(np.diff(edges)):
            yield int(k), slice(int(edges[k]), int(edges[k + 1]))

    def commit(self) -> None:
        """Record the rows as applied, sender by sender."""
        for k, part in self.groups():
            self.atts[k].applied[self.peer[part]] = self.rows[part]


Describe = Callable[[int], tuple[str, ...]]  # sequence number → what that message did


@dataclass
class HtbMoves:
    """The changed pairs whose HTB class rate moves this step, packed as one buffer of class
    changes, grouped by sender; both backends put each sender's part first in its batch."""

    changes: Changes
    owner: np.ndarray
    peer: np.ndarray
    rates: np.ndarray
    payload: bytes
    edges: np.ndarray  # start of each sender's messages in ``payload``; len(atts) + 1

    @classmethod
    def of(cls, changes: Changes, moved: np.ndarray, rates: np.ndarray) -> HtbMoves:
        """``moved`` (bool per change): which pairs' classes get ``rates`` (per change)."""
        owner, peer, new = changes.owner[moved], changes.peer[moved], rates[moved]
        ifindex = np.array([a.ifindex for a in changes.atts], dtype=np.int64)
        classids = changes.gather([a.classids for a in changes.atts])[moved]
        payload = htb_class_batch(ifindex[owner], classids, new, BATCH_SEQ_BASE)
        return cls(changes, owner, peer, new, payload, changes.bounds(owner))

    def __len__(self) -> int:
        return len(self.owner)

    def part(self, k: int) -> bytes:
        """Sender ``k``'s class changes (numbered from BATCH_SEQ_BASE across all senders)."""
        size = HTB_CLASS.itemsize
        return self.payload[int(self.edges[k]) * size : int(self.edges[k + 1]) * size]

    def senders(self) -> Iterator[int]:
        """The senders with at least one moved class."""
        for k in np.flatnonzero(np.diff(self.edges)):
            yield int(k)

    def describe(self, k: int, seq: int) -> tuple[str, ...] | None:
        """What message ``seq`` of sender ``k``'s batch did, if it is one of these."""
        j = seq - BATCH_SEQ_BASE
        if int(self.edges[k]) <= j < int(self.edges[k + 1]):
            return ("change htb class of peer", self.changes.atts[k].peer_ids[self.peer[j]])
        return None

    def commit(self, k: int) -> None:
        """Record sender ``k``'s classes at their new rates (once its batch is sent)."""
        part = slice(int(self.edges[k]), int(self.edges[k + 1]))
        self.changes.atts[k].htb_rate[self.peer[part]] = self.rates[part]
