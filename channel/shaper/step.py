"""One step's changes across many senders, as flat arrays grouped by sender.

Both apply paths end here: ``apply`` (one sender, a mapping) and ``apply_matrix`` (every
sender, the ΔQ model's arrays). Backends receive a ``Changes`` and pack one netlink batch per
sender that has changes (and, for the nfqueue backend, one scheduler message for the whole
step), so the per-step cost is a few numpy operations plus one ``sendmsg`` per changed sender.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from channel.shaper.base import Attachment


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
