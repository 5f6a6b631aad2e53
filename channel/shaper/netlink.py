"""rtnetlink for the shaper: sockets bound to a robot's netns, and tc messages packed by hand.

Why by hand: a full reprogram is 11,990 HTB class (and netem) changes. pyroute2's generic
encoder costs tens of microseconds per message and waits for the reply of each request; here
a message is one ``struct.pack`` (a few microseconds), all messages for one namespace go to
the kernel in ONE ``sendmsg`` (rtnetlink processes every message in the buffer), and the
acks are read back in bulk. The message layouts are those of ``linux/pkt_sched.h``; the unit
tests decode them with pyroute2's own parser to check them.

Namespaces: a netlink socket stays bound to the netns it was created in. ``netns_socket``
enters the target netns on the calling thread only (:func:`channel.netns.entered_netns`),
creates the socket, and returns to the thread's original netns before anything else can run on it.
"""

from __future__ import annotations

import errno
import fcntl
import os
import select
import socket
import struct
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

from channel.netns import entered_netns

NETLINK_ROUTE = 0
SOL_NETLINK = 270
NETLINK_EXT_ACK = 11
NETLINK_CAP_ACK = 10
SO_SNDBUFFORCE = 32
SO_RCVBUFFORCE = 33
SOCKET_BUFFER = 8 << 20

RTM_NEWLINK = 16
RTM_GETLINK = 18
RTM_SETLINK = 19
RTM_NEWQDISC = 36
RTM_DELQDISC = 37
RTM_NEWTCLASS = 40
NLM_F_REQUEST = 0x1
NLM_F_ACK = 0x4
NLM_F_EXCL = 0x200
NLM_F_CREATE = 0x400
NLMSG_ERROR = 2
NLMSGERR_ATTR_MSG = 1
NLM_F_ACK_TLVS = 0x200

TC_H_ROOT = 0xFFFFFFFF
TCA_KIND = 1
TCA_OPTIONS = 2
TCA_HTB_PARMS = 1
TCA_HTB_INIT = 2
TCA_HTB_DIRECT_QLEN = 5
TCA_HTB_RATE64 = 6
TCA_HTB_CEIL64 = 7
TCA_NETEM_LATENCY64 = 10
TCA_NETEM_JITTER64 = 11
TC_LINKLAYER_ETHERNET = 1
#: HTB's ``buffer`` is in psched ticks of 64 ns (PSCHED_SHIFT = 6).
PSCHED_TICK_NS = 64
U32_MAX = 0xFFFFFFFF
#: Prebuilt step batches number their messages from here (acked requests count up from 1).
BATCH_SEQ_BASE = 0x80000000

_NLMSGHDR = struct.Struct("=IHHII")
_TCMSG = struct.Struct("=BxxxiIII")
_NLA = struct.Struct("=HH")
_IFINFOMSG = struct.Struct("=BxHiII")
AF_BRIDGE = 7
NLA_F_NESTED = 0x8000
IFLA_ADDRESS, IFLA_IFNAME, IFLA_LINK, IFLA_MASTER, IFLA_PROTINFO = 1, 3, 5, 10, 12
IFLA_LINK_NETNSID = 37
RTM_NEWNSID, RTM_GETNSID = 88, 90
NETNSA_NSID, NETNSA_FD = 1, 3
IFLA_BRPORT_UNICAST_FLOOD = 9
_RATESPEC = struct.Struct("=BBHhHI")
_HTB_GLOB = struct.Struct("=IIIII")
_NETEM_QOPT = struct.Struct("=IIIIII")
#: A whole HTB class message with 32-bit rates, packed in one call (the per-step hot path):
#: nlmsghdr, tcmsg, TCA_KIND "htb", TCA_OPTIONS { TCA_HTB_PARMS tc_htb_opt }.
_HTB_CLASS_MSG = struct.Struct("=IHHII BxxxiIII HH4s HH HH BBHhHI BBHhHI IIIII")


What = str | tuple[str, ...]


class NetlinkError(OSError):
    """A netlink request the kernel refused; ``what`` names the request."""

    def __init__(self, code: int, what: What, detail: str = "") -> None:
        what = what if isinstance(what, str) else " ".join(what)
        text = f"{what}: {os.strerror(code)}" + (f" ({detail})" if detail else "")
        super().__init__(code, text)
        self.what = what


def nla(kind: int, payload: bytes) -> bytes:
    """One netlink attribute, padded to 4 bytes."""
    length = _NLA.size + len(payload)
    return _NLA.pack(length, kind) + payload + b"\0" * (-length % 4)


def tcmsg(msg_type: int, flags: int, ifindex: int, handle: int, parent: int, attrs: bytes) -> bytes:
    """A tc request without header length/seq filled in (``RtnlSocket`` numbers them)."""
    body = _TCMSG.pack(0, ifindex, handle, parent, 0) + attrs
    return _NLMSGHDR.pack(_NLMSGHDR.size + len(body), msg_type, flags, 0, 0) + body


def bridge_port_flood(ifindex: int, flood: bool) -> bytes:
    """Turn a bridge port's flooding of unknown unicast on or off (``bridge link set dev X
    flood off``): off, a unicast frame reaches its layer-2 next hop or nobody."""
    body = _IFINFOMSG.pack(AF_BRIDGE, 0, ifindex, 0, 0) + nla(
        IFLA_PROTINFO | NLA_F_NESTED, nla(IFLA_BRPORT_UNICAST_FLOOD, bytes([int(flood)])))
    return _NLMSGHDR.pack(_NLMSGHDR.size + len(body), RTM_SETLINK,
                          NLM_F_REQUEST | NLM_F_ACK, 0, 0) + body


@dataclass(frozen=True)
class Link:
    """What ``RtnlSocket.link`` reads of one interface: its name, the ifindex of its other end
    (a veth's peer, in the peer's namespace; 0 if none) and of its bridge (0 if none); its
    MAC, and the id this namespace gives the peer's (-1: the peer is here, or none)."""

    ifindex: int
    name: str
    peer: int
    master: int
    address: str = ""
    peer_netnsid: int = -1


def _ratespec(rate_bytes: int) -> bytes:
    return _RATESPEC.pack(0, TC_LINKLAYER_ETHERNET, 0, 0, 0, min(rate_bytes, U32_MAX))


def htb_qdisc_add(ifindex: int, handle: int = 0x10000) -> bytes:
    """Root HTB qdisc; unclassified packets (ARP) take HTB's direct, unshaped path."""
    glob = _HTB_GLOB.pack(3, 10, 0, 0, 0)
    opts = nla(TCA_HTB_INIT, glob) + nla(TCA_HTB_DIRECT_QLEN, struct.pack("=I", 1000))
    attrs = nla(TCA_KIND, b"htb\0") + nla(TCA_OPTIONS, opts)
    flags = NLM_F_REQUEST | NLM_F_ACK | NLM_F_CREATE | NLM_F_EXCL
    return tcmsg(RTM_NEWQDISC, flags, ifindex, handle, TC_H_ROOT, attrs)


def htb_class(
    ifindex: int,
    classid: int,
    rate_bps: int,
    burst_bytes: int,
    quantum: int,
    create: bool,
    ack: bool = True,
) -> bytes:
    """Add (``create``) or change one HTB class with rate = ceil = ``rate_bps``."""
    rate_bytes = rate_bps // 8
    ticks = burst_bytes * 1_000_000_000 // max(rate_bytes, 1) // PSCHED_TICK_NS
    flags = NLM_F_REQUEST | (NLM_F_ACK if ack else 0) | (NLM_F_CREATE | NLM_F_EXCL if create else 0)
    if rate_bytes < U32_MAX and ticks <= U32_MAX:
        return _HTB_CLASS_MSG.pack(
            _HTB_CLASS_MSG.size, RTM_NEWTCLASS, flags, 0, 0,
            0, ifindex, classid, classid & 0xFFFF0000, 0,
            8, TCA_KIND, b"htb\0",
            52, TCA_OPTIONS,
            48, TCA_HTB_PARMS,
            0, TC_LINKLAYER_ETHERNET, 0, 0, 0, rate_bytes,
            0, TC_LINKLAYER_ETHERNET, 0, 0, 0, rate_bytes,
            ticks, ticks, quantum, 0, 0,
        )  # fmt: skip
    parms = _ratespec(rate_bytes) * 2 + struct.pack(
        "=IIIII", min(ticks, U32_MAX), min(ticks, U32_MAX), quantum, 0, 0
    )
    opts = nla(TCA_HTB_PARMS, parms)
    if rate_bytes >= U32_MAX:
        rate64 = struct.pack("=Q", rate_bytes)
        opts += nla(TCA_HTB_RATE64, rate64) + nla(TCA_HTB_CEIL64, rate64)
    attrs = nla(TCA_KIND, b"htb\0") + nla(TCA_OPTIONS, opts)
    return tcmsg(RTM_NEWTCLASS, flags, ifindex, classid, classid & 0xFFFF0000, attrs)


def netem_qdisc(
    ifindex: int,
    handle: int,
    parent: int,
    *,
    delay_us: int,
    jitter_us: int,
    loss_u32: int,
    limit: int,
    create: bool,
    ack: bool = True,
) -> bytes:
    """Add or change a netem leaf. Its TCA_OPTIONS is a struct followed by attributes."""
    qopt = _NETEM_QOPT.pack(
        min(delay_us * 1000 // PSCHED_TICK_NS, U32_MAX),
        limit,
        loss_u32,
        0,
        0,
        min(jitter_us * 1000 // PSCHED_TICK_NS, U32_MAX),
    )
    extra = nla(TCA_NETEM_LATENCY64, struct.pack("=q", delay_us * 1000)) + nla(
        TCA_NETEM_JITTER64, struct.pack("=q", jitter_us * 1000)
    )
    attrs = nla(TCA_KIND, b"netem\0") + nla(TCA_OPTIONS, qopt + extra)
    flags = NLM_F_REQUEST | (NLM_F_ACK if ack else 0) | (NLM_F_CREATE | NLM_F_EXCL if create else 0)
    return tcmsg(RTM_NEWQDISC, flags, ifindex, handle, parent, attrs)


def root_qdisc_delete(ifindex: int) -> bytes:
    """Delete the root qdisc: its classes, leaves and filters go with it."""
    return tcmsg(RTM_DELQDISC, NLM_F_REQUEST | NLM_F_ACK, ifindex, 0, TC_H_ROOT, b"")


def loss_to_u32(probability: float) -> int:
    """netem's loss field: probability scaled to 0..2³²−1 (tc's ``loss P%`` means P/100)."""
    return min(U32_MAX, round(probability * U32_MAX))


@dataclass(frozen=True, slots=True)
class Request:
    """One message to send and the words to name it by in an error (joined only then)."""

    message: bytes
    what: What


def _ext_ack_text(payload: bytes, offset: int) -> str:
    while offset + _NLA.size <= len(payload):
        length, kind = _NLA.unpack_from(payload, offset)
        if length < _NLA.size:
            break
        if kind == NLMSGERR_ATTR_MSG:
            return payload[offset + 4 : offset + length].rstrip(b"\0").decode(errors="replace")
        offset += (length + 3) & ~3
    return ""


@dataclass(frozen=True, slots=True)
class Reply:
    """One message of a buffer the kernel sent back (``replies``)."""

    kind: int
    flags: int
    seq: int
    message: bytes  # the whole message, header included

    @property
    def code(self) -> int:
        """An NLMSG_ERROR's errno (0 for an ack, or for any other message)."""
        return -struct.unpack_from("=i", self.message, 16)[0] if self.kind == NLMSG_ERROR else 0

    def error(self, what: What) -> NetlinkError:
        """This reply's failure, with the kernel's extended-ack text when it gave one."""
        detail = _ext_ack_text(self.message, 36) if self.flags & NLM_F_ACK_TLVS else ""
        return NetlinkError(self.code, what, detail)


def replies(data: bytes) -> Iterator[Reply]:
    """Every netlink message in one buffer of replies, in order (rtnetlink's and nf_tables')."""
    offset = 0
    while offset + _NLMSGHDR.size <= len(data):
        length, kind, flags, seq, _ = _NLMSGHDR.unpack_from(data, offset)
        if length < _NLMSGHDR.size:
            raise NetlinkError(errno.EPROTO, "netlink reply", "malformed")
        yield Reply(kind, flags, seq, data[offset : offset + length])
        offset += (length + 3) & ~3


#: Long-lived sockets move up to here, and leave the descriptors below FD_SETSIZE (1,024) to
#: code that still calls select() on what it opens: libnftables in this process does, and glibc
#: aborts past 1,024. A socket per robot would take them all at a few hundred robots.
HIGH_FD = 1024


def kept_high(sock: socket.socket) -> socket.socket:
    """``sock`` moved to a descriptor at or above ``HIGH_FD`` (as it is, if the process may
    not have that many)."""
    try:
        fd = fcntl.fcntl(sock.fileno(), fcntl.F_DUPFD_CLOEXEC, HIGH_FD)
    except OSError:
        return sock
    high = socket.socket(fileno=fd)
    high.settimeout(sock.gettimeout())
    sock.close()
    return high


def ready_now(fds: Sequence[int]) -> list[int]:
    """Those of ``fds`` with something to read now (no wait). poll, not select: an experiment
    of a few hundred robots has a socket per robot, and select cannot take a descriptor past
    FD_SETSIZE (1,024; glibc aborts the process)."""
    poller = select.poll()
    for fd in fds:
        poller.register(fd, select.POLLIN)
    return [fd for fd, _ in poller.poll(0)]


class RtnlSocket:
    """A NETLINK_ROUTE socket (in whatever netns it was made in) that sends in batches."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock
        self._seq = 0

    @classmethod
    def open(cls, netns_path: str | None = None) -> RtnlSocket:
        """Open a socket in ``netns_path`` (None: the caller's own netns)."""
        if netns_path is None:
            return cls(_new_socket())
        with entered_netns(netns_path):
            return cls(_new_socket())

    def fileno(self) -> int:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()

    def transact(self, requests: Sequence[Request], ignore: frozenset[int] = frozenset()) -> None:
        """Send every request in one ``sendmsg``, read all acks, raise on the first error.

        Error codes in ``ignore`` count as success (teardown tolerates ENOENT).
        """
        if not requests:
            return
        first = self._seq + 1
        self._seq += len(requests)
        self._sock.sendall(self._numbered(requests, first))
        self._collect(first, requests, ignore)

    def link(self, ifindex: int) -> Link:
        """One interface of this socket's namespace (RTM_GETLINK)."""
        body = _IFINFOMSG.pack(socket.AF_UNSPEC, 0, ifindex, 0, 0)
        reply = self._ask(RTM_GETLINK, body, RTM_NEWLINK, f"get link {ifindex}")
        return _parse_link(ifindex, reply[32:])

    def nsid_of(self, netns_fd: int) -> int:
        """The id this socket's namespace gives the namespace open at ``netns_fd``
        (RTM_GETNSID); -1 if it gives none (it knows of no link into it)."""
        body = struct.pack("=Bxxx", socket.AF_UNSPEC) + nla(NETNSA_FD, struct.pack("=I",
                                                                                  netns_fd))
        reply = self._ask(RTM_GETNSID, body, RTM_NEWNSID,
                          f"get the id of namespace fd {netns_fd}")
        attrs = _attributes(reply[_NLMSGHDR.size + 4:])
        return struct.unpack("=i", attrs[NETNSA_NSID][:4])[0] if NETNSA_NSID in attrs else -1

    def _ask(self, kind: int, body: bytes, answer: int, what: What) -> bytes:
        """One request and its one reply of type ``answer`` (the whole message)."""
        self._seq += 1
        self._sock.sendall(_NLMSGHDR.pack(_NLMSGHDR.size + len(body), kind, NLM_F_REQUEST,
                                          self._seq, 0) + body)
        while True:
            for reply in replies(self._sock.recv(1 << 16)):
                if reply.seq == self._seq and reply.kind == NLMSG_ERROR:
                    raise reply.error(what)
                if reply.seq == self._seq and reply.kind == answer:
                    return reply.message

    def send_batch(self, payload: bytes) -> None:
        """Send a prebuilt batch (numbered by the caller, no ACKs asked) in one ``sendmsg``.

        rtnetlink handles every message synchronously inside ``sendmsg``; the kernel reports
        failures even unasked, so when it returns every error is already queued on the socket
        (``drain_errors`` finds them; the shaper checks all its sockets with one ``select``).
        """
        if payload:
            self._sock.sendall(payload)

    def drain_errors(self, describe: Callable[[int], What]) -> None:
        """Read whatever the kernel queued on this socket; raise the first error in it."""
        failure = None
        while True:
            try:
                data = self._sock.recv(1 << 16, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
            failure = failure or self._batch_error(data, describe)
        if failure is not None:
            raise failure

    @staticmethod
    def _batch_error(data: bytes, describe: Callable[[int], What]) -> NetlinkError | None:
        for reply in replies(data):
            if reply.code:
                return reply.error(describe(reply.seq))
        return None

    @staticmethod
    def _numbered(requests: Sequence[Request], first: int) -> bytes:
        return b"".join(
            r.message[:8] + struct.pack("=I", n & U32_MAX) + r.message[12:]
            for n, r in enumerate(requests, start=first)
        )

    @staticmethod
    def _first_error(
        data: bytes, first: int, requests: Sequence[Request], ignore: frozenset[int]
    ) -> tuple[int, NetlinkError | None]:
        """(acks seen, first error) in one buffer of replies."""
        acks, failure = 0, None
        for reply in replies(data):
            if reply.kind == NLMSG_ERROR and first <= reply.seq < first + len(requests):
                acks += 1
                if reply.code and failure is None and reply.code not in ignore:
                    failure = reply.error(requests[reply.seq - first].what)
        return acks, failure

    def _collect(self, first: int, requests: Sequence[Request], ignore: frozenset[int]) -> None:
        pending = len(requests)
        failure: NetlinkError | None = None
        while pending > 0:
            acks, error = self._first_error(self._sock.recv(1 << 20), first, requests, ignore)
            pending -= acks
            failure = failure or error
        if failure is not None:
            raise failure


def _attributes(attrs: bytes) -> dict[int, bytes]:
    """A message's top-level attributes by type (the last of each)."""
    found: dict[int, bytes] = {}
    offset = 0
    while offset + _NLA.size <= len(attrs):
        length, kind = _NLA.unpack_from(attrs, offset)
        if length < _NLA.size:
            break
        found[kind & ~NLA_F_NESTED] = attrs[offset + _NLA.size : offset + length]
        offset += (length + 3) & ~3
    return found


def _parse_link(ifindex: int, attrs: bytes) -> Link:
    found = _attributes(attrs)
    u32 = lambda kind: struct.unpack("=I", found[kind][:4])[0] if kind in found else 0  # noqa: E731
    name = found.get(IFLA_IFNAME, b"").split(b"\0", 1)[0].decode()
    address = ":".join(f"{b:02x}" for b in found.get(IFLA_ADDRESS, b""))
    netnsid = struct.unpack("=i", found[IFLA_LINK_NETNSID][:4])[0] \
        if IFLA_LINK_NETNSID in found else -1
    return Link(ifindex, name, u32(IFLA_LINK), u32(IFLA_MASTER), address, netnsid)


def _new_socket() -> socket.socket:
    sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, NETLINK_ROUTE)
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_SNDBUFFORCE, SOCKET_BUFFER)
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, SOCKET_BUFFER)
        sock.setsockopt(SOL_NETLINK, NETLINK_CAP_ACK, 1)
        sock.setsockopt(SOL_NETLINK, NETLINK_EXT_ACK, 1)
        sock.bind((0, 0))
    except OSError:
        sock.close()
        raise
    return kept_high(sock)
