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

from channel.shaper.base import KernelShaper
from channel.shaper.batch import NETEM, netem_batch, row_htb_rates
from channel.shaper.netlink import BATCH_SEQ_BASE, Request, loss_to_u32, netem_qdisc
from channel.shaper.spec import CUT, QuantisedDeltaQ, netem_limit
from channel.shaper.step import Attachment, Changes, HtbMoves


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
        rates = row_htb_rates(changes.rows)
        htb = HtbMoves.of(changes, rates != changes.gather([a.htb_rate for a in changes.atts]),
                          rates)
        ifindex = [a.ifindex for a in changes.atts]
        first_leaf = BATCH_SEQ_BASE + len(htb)  # leaves are numbered after every class change
        leaves = netem_batch(
            [ifindex[k] for k in changes.owner],
            changes.gather([a.netem_handles for a in changes.atts]),
            changes.gather([a.classids for a in changes.atts]),
            changes.rows,
            first_leaf,
        )
        n_edges, size = changes.bounds(), NETEM.itemsize
        batches = []
        for k, _ in changes.groups():
            att = changes.atts[k]
            payload = htb.part(k) + leaves[int(n_edges[k]) * size : int(n_edges[k + 1]) * size]

            def describe(seq: int, k: int = k, att: Attachment = att) -> tuple[str, ...]:
                return htb.describe(k, seq) or (
                    "change netem leaf of peer", att.peer_ids[changes.peer[seq - first_leaf]])

            batches.append((att, payload, describe))
            htb.commit(k)
        self._send_batches(batches)
