"""The model against the packets: per captured pair, what was sent, delivered, lost, and how
late, from the capture itself, next to the ΔQ the model gave the pair at those steps.

A packet is the same on both taps when its IP packet is: the bytes from the IP header on, the
TTL and header checksum left out (a router's changes) and the transport's checksum too (on
the sent tap it may still be the partial sum that checksum offload leaves), as far as both
copies reach (the delivered tap's frame has its Ethernet header first).

A datagram longer than the link's MTU leaves the sender whole (the sent tap is ahead of IP
fragmentation) and arrives as fragments, each shaped, so each lost, on its own: it counts as
delivered once every fragment arrived (its first one gives its key, with the length and
fragment fields left out; its last one the time), and the model's loss for it is that of all
its fragments getting through, 1 − (1 − p)^fragments.
"""

from __future__ import annotations

import ipaddress
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from channel.capture.capture import DELIVERED, SENT
from channel.capture.pcapng import LINKTYPE_RAW, Packet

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
        head[2:4] = b"\0\0"  # total length: a fragment's is its own
        head[6:8] = b"\0\0"  # flags and fragment offset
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
    sent_fragments: list[int] = field(default_factory=list)  # per sent datagram with a step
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
                     "loss": round(self.lost / self.sent, 4) if self.sent else None,
                     "fragmented": sum(1 for k in self.sent_fragments if k > 1)}
        if self.delays_ms:
            d = np.array(self.delays_ms)
            out["delay_ms"] = {"median": round(float(np.median(d)), 3),
                               "p5": round(float(np.percentile(d, 5)), 3),
                               "p95": round(float(np.percentile(d, 95)), 3),
                               "mean": round(float(d.mean()), 3)}
        if model and self.sent:
            # a datagram of k fragments gets through when all k do
            losses = [1.0 - (1.0 - model[s][0]) ** k
                      for s, k in zip(self.sent_steps, self.sent_fragments, strict=True)
                      if s in model]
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
    packets = list(packets)
    fragment_bytes = _fragment_payload(packets)
    sent: dict[str, list[list]] = {}  # [key, ns, destination, step, fragments]
    sent_groups: dict[tuple, list] = {}  # (space, fragment id) → [its entry, fragments seen]
    delivered: dict[str, dict[bytes, tuple[int, int | None]]] = {}
    pieces: dict[str, dict[tuple, _Datagram]] = {}
    for p in packets:
        space, _, kind = p.interface.rpartition(":")
        if kind == SENT:
            # by the interface's link type: a frame's first byte is a MAC's, which may look
            # like an IP version nibble
            raw = p.link_type == LINKTYPE_RAW
            ip = p.data if raw else ip_of_frame(p.data)
            if ip is None:
                continue
            if _is_fragment(ip):  # fragmented before the tap (the medium's, on the bridge)
                group = sent_groups.setdefault((space, _fragment_id(ip)), [None, 0])
                group[1] += 1
                if int.from_bytes(ip[6:8], "big") & 0x1FFF == 0 and (only is None or only(ip)):
                    group[0] = [ip_key(ip), p.timestamp_ns, ip_destination(ip),
                                step_of(p.comment), 1]
                    sent.setdefault(space, []).append(group[0])
            elif only is None or only(ip):  # whole: fragmented, if at all, after the tap
                length = p.original_length if raw else p.original_length - ETHER_HEADER
                sent.setdefault(space, []).append(
                    [ip_key(ip), p.timestamp_ns, ip_destination(ip), step_of(p.comment),
                     _fragments(length, ip, fragment_bytes)])
        elif kind == DELIVERED:
            ip = ip_of_frame(p.data)
            if ip is None:
                continue
            here = delivered.setdefault(space, {})
            if not _is_fragment(ip):
                here.setdefault(ip_key(ip), (p.timestamp_ns, step_of(p.comment)))
                continue
            whole = pieces.setdefault(space, {}).setdefault(_fragment_id(ip), _Datagram())
            if whole.add(ip, p.original_length - ETHER_HEADER, p.timestamp_ns,
                         step_of(p.comment)):
                assert whole.key is not None
                here.setdefault(whole.key, (whole.last_ns, whole.step))
    for entry, seen_fragments in sent_groups.values():
        if entry is not None:
            entry[4] = seen_fragments
    wanted = pairs if pairs is not None else [(a, b) for a in sent for b in delivered if a != b]
    out: dict[tuple[str, str], PairCount] = {}
    for a, b in wanted:
        count = PairCount(a, b)
        target = addresses.get(b)
        seen = delivered.get(b, {})
        for key, ts, dst, step, fragments in sent.get(a, []):
            if dst != target and not _to_all(dst, to_all):
                continue
            count.sent += 1
            if step is not None:
                count.sent_steps.append(step)
                count.sent_fragments.append(fragments)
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


def _is_fragment(ip: bytes) -> bool:
    """An IPv4 fragment: more fragments follow, or it is not the first."""
    return ip[0] >> 4 == 4 and len(ip) >= 20 and int.from_bytes(ip[6:8], "big") & 0x3FFF != 0


def _fragment_id(ip: bytes) -> tuple:
    return (ip[12:16], ip[16:20], ip[4:6], ip[9])  # source, destination, identification, protocol


@dataclass
class _Datagram:
    """The fragments of one IPv4 datagram seen on a delivered tap."""

    key: bytes | None = None  # the first fragment's ip_key: the sent copy's
    got: int = 0  # payload bytes of the fragments seen
    total: int | None = None  # the whole payload's length, once the last fragment is seen
    last_ns: int = 0
    step: int | None = None
    done: bool = False

    def add(self, ip: bytes, length: int, ts: int, step: int | None) -> bool:
        """One fragment (``length``: its IP packet's own); True when this one completes it."""
        if self.done:
            return False
        header = (ip[0] & 0x0F) * 4
        field = int.from_bytes(ip[6:8], "big")
        offset, more = (field & 0x1FFF) * 8, bool(field & 0x2000)
        self.got += length - header
        if offset == 0:
            self.key = ip_key(ip)
        if not more:
            self.total = offset + length - header
        if ts >= self.last_ns:
            self.last_ns, self.step = ts, step
        self.done = self.key is not None and self.total is not None and self.got >= self.total
        return self.done


def _fragment_payload(packets: list[Packet]) -> int:
    """The payload bytes of a full fragment on this network, from the first fragment seen
    with more to follow (the MTU less the IP header, a multiple of 8); 1,480 (a 1,500-byte
    MTU) when none was."""
    for p in packets:
        ip = ip_of_frame(p.data) if p.interface.endswith(f":{DELIVERED}") else None
        if ip is not None and _is_fragment(ip) and int.from_bytes(ip[6:8], "big") & 0x2000:
            return p.original_length - ETHER_HEADER - (ip[0] & 0x0F) * 4
    return 1480


def _fragments(length: int, ip: bytes, payload: int) -> int:
    """How many IP packets a sent datagram of ``length`` bytes travels as."""
    if not ip or ip[0] >> 4 != 4 or len(ip) < 20:
        return 1
    header = (ip[0] & 0x0F) * 4
    return max(1, math.ceil((length - header) / payload)) if length > payload + header else 1
