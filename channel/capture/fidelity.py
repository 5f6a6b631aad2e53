"""The model against the packets: per captured pair, what was sent, delivered, lost, and how
late, from the capture itself, next to the ΔQ the model gave the pair at those steps.

A packet is the same on both taps when its IP packet is: the bytes from the IP header on, the
TTL and header checksum left out (a router's changes) and the transport's checksum too (on
the sent tap it may still be the partial sum that checksum offload leaves), as far as both
copies reach (the delivered tap's frame has its Ethernet header first).
"""

from __future__ import annotations

import ipaddress
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from channel.capture.capture import DELIVERED, SENT
from channel.capture.pcapng import Packet

ETHER_HEADER = 14
KEY_BYTES = 64  # IP header and the first bytes of its payload: enough to tell datagrams apart


def ip_of_frame(data: bytes) -> bytes | None:
    """The IP packet in an Ethernet frame (IPv4 or IPv6, no VLAN tag), else None."""
    if len(data) < ETHER_HEADER:
        return None
    ethertype = int.from_bytes(data[12:14], "big")
    return data[ETHER_HEADER:] if ethertype in (0x0800, 0x86DD) else None


#: Where the transport's checksum is, by IP protocol number: on the way out it is still the
#: pseudo-header's partial sum (checksum offload), and is completed later on the path.
CHECKSUM_AT = {6: 16, 17: 6, 1: 2, 58: 2}


def ip_key(ip: bytes) -> bytes:
    """What identifies one IP packet on both taps (module docstring)."""
    head = bytearray(ip[:KEY_BYTES])
    if head and head[0] >> 4 == 4 and len(head) >= 20:
        head[8] = 0  # TTL
        head[10:12] = b"\0\0"  # header checksum
        protocol, start = head[9], (head[0] & 0x0F) * 4
    elif head and head[0] >> 4 == 6 and len(head) >= 40:
        head[7] = 0  # hop limit
        protocol, start = head[6], 40
    else:
        return bytes(head)
    at = CHECKSUM_AT.get(protocol)
    if at is not None and start + at + 2 <= len(head):
        head[start + at : start + at + 2] = b"\0\0"
    return bytes(head)


def ip_destination(ip: bytes) -> str | None:
    if ip and ip[0] >> 4 == 4 and len(ip) >= 20:
        return str(ipaddress.IPv4Address(ip[16:20]))
    if ip and ip[0] >> 4 == 6 and len(ip) >= 40:
        return str(ipaddress.IPv6Address(ip[24:40]))
    return None


def step_of(comment: str) -> int | None:
    for part in comment.split():
        if part.startswith("step="):
            return int(part[5:])
    return None


@dataclass
class PairCount:
    """One ordered pair's packets: those the sender addressed to the receiver (or to all)."""

    sender: str
    receiver: str
    sent: int = 0
    delivered: int = 0
    delays_ms: list[float] = field(default_factory=list)
    sent_steps: list[int] = field(default_factory=list)
    delivered_steps: list[int] = field(default_factory=list)

    @property
    def lost(self) -> int:
        return self.sent - self.delivered

    def summary(self, model: Mapping[int, tuple[float, float]] | None = None) -> dict:
        """Counts and measured delay; with ``model`` (step → (loss, delay ms) the model gave
        the pair), the model's loss and delay over the same packets and the loss's 99 %
        interval (a normal approximation of the binomial, for a summary to read)."""
        out: dict = {"sender": self.sender, "receiver": self.receiver, "sent": self.sent,
                     "delivered": self.delivered, "lost": self.lost,
                     "loss": round(self.lost / self.sent, 4) if self.sent else None}
        if self.delays_ms:
            d = np.array(self.delays_ms)
            out["delay_ms"] = {"median": round(float(np.median(d)), 3),
                               "p5": round(float(np.percentile(d, 5)), 3),
                               "p95": round(float(np.percentile(d, 95)), 3),
                               "mean": round(float(d.mean()), 3)}
        if model and self.sent:
            losses = [model[s][0] for s in self.sent_steps if s in model]
            delays = [model[s][1] for s in self.delivered_steps if s in model]
            if losses:
                p = float(np.mean(losses))
                spread = 2.576 * math.sqrt(max(p * (1 - p), 0.0) / len(losses))
                out["model"] = {"loss": round(p, 4),
                                "loss_99": [round(max(0.0, p - spread), 4),
                                            round(min(1.0, p + spread), 4)],
                                "delay_ms": round(float(np.mean(delays)), 3) if delays else None}
        return out


def udp_destination_port(ip: bytes) -> int | None:
    """A UDP datagram's destination port (IPv4 or IPv6 without extension headers)."""
    if ip and ip[0] >> 4 == 4 and len(ip) >= 20 and ip[9] == 17:
        start = (ip[0] & 0x0F) * 4
    elif ip and ip[0] >> 4 == 6 and len(ip) >= 40 and ip[6] == 17:
        start = 40
    else:
        return None
    return int.from_bytes(ip[start + 2 : start + 4], "big") if len(ip) >= start + 4 else None


def pair_counts(packets: Iterable[Packet], addresses: Mapping[str, str],
                pairs: Sequence[tuple[str, str]] | None = None,
                broadcasts: Iterable[str] = (),
                only: Callable[[bytes], bool] | None = None) -> dict[tuple[str, str], PairCount]:
    """Match each captured sender's sent packets with each captured receiver's delivered ones.

    ``addresses``: every captured space's experiment-network address. A packet counts for the
    pair (A, B) when A sent it to B's address, to a multicast group, to 255.255.255.255 or to
    one of ``broadcasts`` (the subnet's); delivered, when B's delivered tap has the same IP
    packet (module docstring). ``only``: the sent packets (their IP bytes) that count."""
    to_all = frozenset(broadcasts) | {"255.255.255.255"}
    sent: dict[str, list[tuple[bytes, int, str | None, int | None]]] = {}
    delivered: dict[str, dict[bytes, tuple[int, int | None]]] = {}
    for p in packets:
        space, _, kind = p.interface.rpartition(":")
        if kind == SENT:
            ip = p.data if p.data[:1] and p.data[0] >> 4 in (4, 6) else ip_of_frame(p.data)
            if ip is not None and (only is None or only(ip)):
                sent.setdefault(space, []).append((ip_key(ip), p.timestamp_ns,
                                                   ip_destination(ip), step_of(p.comment)))
        elif kind == DELIVERED:
            ip = ip_of_frame(p.data)
            if ip is not None:
                delivered.setdefault(space, {}).setdefault(
                    ip_key(ip), (p.timestamp_ns, step_of(p.comment)))
    wanted = pairs if pairs is not None else [(a, b) for a in sent for b in delivered if a != b]
    out: dict[tuple[str, str], PairCount] = {}
    for a, b in wanted:
        count = PairCount(a, b)
        target = addresses.get(b)
        seen = delivered.get(b, {})
        for key, ts, dst, step in sent.get(a, []):
            if dst != target and not _to_all(dst, to_all):
                continue
            count.sent += 1
            if step is not None:
                count.sent_steps.append(step)
            got = seen.get(key)
            if got is not None:
                count.delivered += 1
                count.delays_ms.append((got[0] - ts) / 1e6)
                if step is not None:
                    count.delivered_steps.append(step)
        out[(a, b)] = count
    return out


def _to_all(dst: str | None, broadcasts: frozenset[str]) -> bool:
    return dst is not None and (dst in broadcasts or ipaddress.ip_address(dst).is_multicast)
