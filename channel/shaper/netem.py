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
from channel.shaper.batch import htb_class_batch, htb_rates, netem_batch
from channel.shaper.netlink import Request, htb_class, loss_to_u32, netem_qdisc
from channel.shaper.spec import (
    CUT,
    QuantisedDeltaQ,
    htb_burst_bytes,
    htb_quantum,
    netem_limit,
)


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


def rate_request(att: Attachment, peer_id: str, rate_bps: int) -> Request:
    peer = att.layout[peer_id]
    message = htb_class(
        att.ifindex,
        peer.classid,
        rate_bps,
        htb_burst_bytes(rate_bps),
        htb_quantum(rate_bps),
        create=False,
        ack=False,
    )
    return Request(message, ("change htb class of peer", peer_id))


class NetemShaper(KernelShaper):
    """HTB + netem leaves, programmed over netlink sockets kept open per namespace."""

    name = "netem"

    def _setup(self, att: Attachment) -> None:
        self._transact(att, [netem_request(att, p, CUT, create=True) for p in att.layout])

    def _program(self, att: Attachment, idx: np.ndarray, q: np.ndarray) -> None:
        """One batch per step: changed HTB rates first, then every changed netem leaf."""
        rates = htb_rates(q)
        moved = rates != att.htb_rate[idx]
        rate_idx = idx[moved]
        first = att.rtnl.reserve(len(rate_idx) + len(idx))
        payload = htb_class_batch(att.ifindex, att.classids[rate_idx], rates[moved], first)
        payload += netem_batch(att.ifindex, att.minors[idx], q, first + len(rate_idx))

        def describe(i: int) -> tuple[str, ...]:
            if i < len(rate_idx):
                return ("change htb class of peer", att.peer_ids[rate_idx[i]])
            return ("change netem leaf of peer", att.peer_ids[idx[i - len(rate_idx)]])

        self._send_batch(att, payload, first, len(rate_idx) + len(idx), describe)
        att.htb_rate[rate_idx] = rates[moved]
