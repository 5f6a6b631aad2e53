"""netem backend: the normal Linux case, everything in the kernel.

Per peer: HTB class ``1:m`` (rate = ceil = bandwidth) with a netem leaf ``(0x1000+m):``
carrying delay, jitter (netem's default uniform ±jitter; netem reorders under jitter) and
loss (netem takes a 32-bit probability; tc's ``loss P%`` is P/100 of it: the shaper converts
the probability itself, never a percent, so the classic 100× bug cannot happen). A cut pair
keeps its class at the minimum rate and gets netem loss 100 %. The netem queue limit covers
rate × (delay + jitter) of minimum-size frames plus a backlog (``spec.netem_limit``).

A step's changes for one sender go to the kernel as one netlink batch (``netlink.py``).
"""

from __future__ import annotations

from collections.abc import Mapping

from channel.shaper.base import Attachment, KernelShaper
from channel.shaper.netlink import Request, htb_class, loss_to_u32, netem_qdisc
from channel.shaper.spec import (
    CUT,
    QuantisedDeltaQ,
    htb_burst_bytes,
    htb_quantum,
    htb_rate_of,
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
    )
    verb = "add" if create else "change"
    return Request(message, f"{verb} netem on 1:{peer.minor:x} (peer {peer_id})")


def rate_request(att: Attachment, peer_id: str, rate_bps: int) -> Request:
    peer = att.layout[peer_id]
    message = htb_class(
        att.ifindex,
        peer.classid,
        rate_bps,
        htb_burst_bytes(rate_bps),
        htb_quantum(rate_bps),
        create=False,
    )
    return Request(message, f"change htb class 1:{peer.minor:x} (peer {peer_id})")


def program_requests(att: Attachment, delta: Mapping[str, QuantisedDeltaQ]) -> list[Request]:
    """The netlink requests that put ``delta`` into effect (rate first, then the leaf)."""
    requests = []
    for peer_id, q in delta.items():
        rate = htb_rate_of(q)
        if att.htb_rate.get(peer_id) != rate:
            requests.append(rate_request(att, peer_id, rate))
        requests.append(netem_request(att, peer_id, q, create=False))
    return requests


class NetemShaper(KernelShaper):
    """HTB + netem leaves, programmed over netlink sockets kept open per namespace."""

    name = "netem"

    def _setup(self, att: Attachment) -> None:
        self._transact(att, [netem_request(att, p, CUT, create=True) for p in att.layout])

    def _program(self, att: Attachment, delta: Mapping[str, QuantisedDeltaQ]) -> None:
        self._transact(att, program_requests(att, delta))
        for peer_id, q in delta.items():
            att.htb_rate[peer_id] = htb_rate_of(q)
