"""netem backend: the normal Linux case, everything in the kernel.

Per peer: HTB class ``1:m`` (rate = ceil = bandwidth) with a netem leaf ``(0x1000+m):``
carrying delay, jitter (netem's default uniform ±jitter; netem reorders under jitter) and
loss (netem takes a 32-bit probability; tc's ``loss P%`` is P/100 of it: the shaper converts
the probability itself, never a percent, so the classic 100× bug cannot happen). A cut pair
keeps its class at the minimum rate and gets netem loss 100 %. The netem queue limit covers
rate × (delay + jitter) of minimum-size frames plus a backlog (``spec.netem_limit``).

A step's changes for one sender go to the kernel as one netlink batch, packed by numpy
(``batch.py``) and sent without asking for ACKs (errors still come back and raise).
"""

from __future__ import annotations

import numpy as np

from channel.shaper.base import Attachment, KernelShaper
from channel.shaper.batch import HTB_CLASS, NETEM, htb_class_batch, htb_rates, netem_batch
from channel.shaper.netlink import BATCH_SEQ_BASE, Request, loss_to_u32, netem_qdisc
from channel.shaper.spec import (
    CUT,
    QuantisedDeltaQ,
    netem_limit,
)
from channel.shaper.step import Changes

#: HTB class id of peer index i is CLASS_BASE + i + 1 (class 1:(i+1), see spec.layout_peers).
CLASS_BASE = 0x10000


def netem_request(att: Attachment, peer_id: str, q: QuantisedDeltaQ, create: bool) -> Request:
    peer = att.layout[peer_id]
    message = netem_qdisc(
        att.ifindex,
        peer.netem_handle,
        peer.classid,
        delay_us=q.delay_us,
        jitter_us=q.jitter_us,
        loss_u32=loss_to_u32(q.loss_probability),
        limit=netem_limit(q),
        create=create,
        ack=create,
    )
    return Request(message, ("add" if create else "change", "netem leaf of peer", peer_id))


class NetemShaper(KernelShaper):
    """HTB + netem leaves, programmed over netlink sockets kept open per namespace."""

    name = "netem"

    def _setup(self, att: Attachment) -> None:
        self._transact(att, [netem_request(att, p, CUT, create=True) for p in att.layout])

    def _program(self, changes: Changes) -> None:
        """One batch per changed sender: its moved HTB rates, then its changed netem leaves."""
        rates = htb_rates(changes.rows)
        moved = rates != changes.gather([a.htb_rate for a in changes.atts])
        ifindex = np.array([a.ifindex for a in changes.atts], dtype=np.int64)
        m_owner, m_peer, m_rates = changes.owner[moved], changes.peer[moved], rates[moved]
        n_moved = len(m_owner)
        htb = htb_class_batch(ifindex[m_owner], CLASS_BASE + m_peer + 1, m_rates, BATCH_SEQ_BASE)
        leaves = netem_batch(
            ifindex[changes.owner], changes.peer + 1, changes.rows, BATCH_SEQ_BASE + n_moved
        )
        h_edges, n_edges = changes.bounds(m_owner), changes.bounds()
        h_size, n_size = HTB_CLASS.itemsize, NETEM.itemsize
        batches = []
        for k, _ in changes.groups():
            att = changes.atts[k]
            h0, h1 = int(h_edges[k]), int(h_edges[k + 1])
            payload = htb[h0 * h_size : h1 * h_size]
            payload += leaves[int(n_edges[k]) * n_size : int(n_edges[k + 1]) * n_size]

            def describe(seq: int, att: Attachment = att) -> tuple[str, ...]:
                j = seq - BATCH_SEQ_BASE
                if 0 <= j < n_moved:
                    return ("change htb class of peer", att.peer_ids[m_peer[j]])
                return ("change netem leaf of peer", att.peer_ids[changes.peer[j - n_moved]])

            batches.append((att, payload, describe))
            att.htb_rate[m_peer[h0:h1]] = m_rates[h0:h1]
        self._send_batches(batches)
