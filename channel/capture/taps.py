"""Where a capture reads packets: one socket per tap, opened inside the namespace it watches.

Two kinds, by where the backend shapes (docs/capture.md):

* :class:`PacketTap`, an ``AF_PACKET`` socket on one interface, one direction: the kernel's
  receive timestamp (ns) and the whole frame. The medium shapes on the bridge, so a robot's
  port on the host carries, inward, what the robot sent before any shaping and, outward, what
  was delivered to it after; the sender-side backends shape at the sender, so what arrives on
  a robot's own interface is what was delivered to it.
* :class:`NflogTap`, the sender-side backends' *sent* tap: their shaping (the NFQUEUE delay
  line, netem, HTB) is in the sender's own output path, so the packet is taken before it, by
  an nft ``log group`` rule in the sender's namespace at an output priority ahead of the
  shaper's chains, read over nfnetlink_log. The kernel gives no timestamp for a packet on its
  way out; it is stamped on arrival here (the queue threshold is one packet, so it is not held).

A tap's ``read()`` returns what it has now as ``(timestamp_ns, data, original_length)``, and
never blocks; ``fileno()`` is for the capture's poll.
"""

from __future__ import annotations

import ctypes
import errno
import socket
import struct
import time
from collections.abc import Callable, Sequence
from typing import Protocol

from channel.netns import Netns, entered_netns
from channel.shaper.netlink import kept_high, nla

ETH_P_ALL = 0x0003
PACKET_OUTGOING = 4
SO_ATTACH_FILTER = 26
SO_TIMESTAMPNS = 35
SO_RCVBUF = 8
RCVBUF_BYTES = 4 << 20  # a burst of a step's traffic waits here while the capture writes
MAX_FRAME = 65_535

#: The nft table a sent tap adds to the sender's namespace; its output chain runs before the
#: shaper's (``channel.shaper.rules``: -10 and 10), so what it logs is what the robot sent.
NFT_TABLE = "rune_capture"
NFT_PRIORITY = -20
NFLOG_GROUP = 7300  # per namespace (nfnetlink_log is per netns): the same in every robot's

# nfnetlink_log (linux/netfilter/nfnetlink_log.h)
_NETLINK_NETFILTER = 12
_NFNL_SUBSYS_ULOG = 4
_NFULNL_MSG_PACKET, _NFULNL_MSG_CONFIG = 0, 1
_NFULA_CFG_CMD, _NFULA_CFG_MODE, _NFULA_CFG_TIMEOUT, _NFULA_CFG_QTHRESH = 1, 2, 3, 4
_NFULNL_CFG_CMD_BIND, _NFULNL_CFG_CMD_UNBIND = 1, 2
_NFULNL_COPY_PACKET = 2
_NFULA_PAYLOAD = 9
_NLM_F_REQUEST, _NLM_F_ACK = 1, 4
_NLMSG_ERROR = 2


class Tap(Protocol):
    def fileno(self) -> int: ...
    def read(self) -> list[tuple[int, bytes, int]]: ...
    def close(self) -> None: ...


class _SockFilter(ctypes.Structure):
    _fields_ = [("code", ctypes.c_uint16), ("jt", ctypes.c_uint8), ("jf", ctypes.c_uint8),
                ("k", ctypes.c_uint32)]


class _SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_uint16), ("filter", ctypes.POINTER(_SockFilter))]


def direction_filter(outgoing: bool) -> bytes:
    """A classic BPF program that keeps one direction only (``skb->pkt_type``), so the other
    is never copied to this socket: ``ld pkttype; jeq OUTGOING; ret``."""
    ld_pkttype = (0x20, 0, 0, 0xFFFFF000 + 4)  # BPF_LD|BPF_W|BPF_ABS, SKF_AD_OFF+SKF_AD_PKTTYPE
    keep, drop = (0x06, 0, 0, MAX_FRAME), (0x06, 0, 0, 0)  # BPF_RET|BPF_K
    jeq = (0x15, 0, 1, PACKET_OUTGOING)  # BPF_JMP|BPF_JEQ|BPF_K: equal → next, else skip one
    program = [ld_pkttype, jeq, keep, drop] if outgoing else [ld_pkttype, jeq, drop, keep]
    return b"".join(struct.pack("HBBI", *op) for op in program)


def _attach_filter(sock: socket.socket, program: bytes) -> None:
    count = len(program) // 8
    ops = (_SockFilter * count).from_buffer_copy(program)
    fprog = _SockFprog(count, ops)
    sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, bytes(fprog))  # the kernel copies it


class PacketTap:
    """Frames on ``ifname`` in ``netns`` in one direction (``outgoing``), kernel-stamped."""

    def __init__(self, netns: Netns, ifname: str, outgoing: bool, snaplen: int) -> None:
        self.snaplen = snaplen
        with entered_netns(netns.path):
            sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        try:
            _attach_filter(sock, direction_filter(outgoing))
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUF, RCVBUF_BYTES)
            sock.bind((ifname, ETH_P_ALL))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self.sock = kept_high(sock)

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> list[tuple[int, bytes, int]]:
        out = []
        while True:
            try:
                data, ancillary, _, _ = self.sock.recvmsg(MAX_FRAME, 64)
            except BlockingIOError:
                return out
            stamp = next((d for level, kind, d in ancillary
                          if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS), None)
            if stamp is not None:
                sec, nsec = struct.unpack("qq", stamp[:16])
                ts = sec * 1_000_000_000 + nsec
            else:
                ts = time.time_ns()
            out.append((ts, data[: self.snaplen], len(data)))

    def close(self) -> None:
        self.sock.close()


def sent_rule(ifname: str, snaplen: int) -> str:
    """The nft script of a sent tap: every packet out of ``ifname``, logged to the group."""
    return (f"table inet {NFT_TABLE} {{\n"
            f'  comment "rune-capture"\n'
            f"  chain sent {{\n"
            f"    type filter hook output priority {NFT_PRIORITY}; policy accept;\n"
            f'    oifname "{ifname}" log group {NFLOG_GROUP} snaplen {snaplen} '
            f"queue-threshold 1\n"
            f"  }}\n"
            f"}}\n")


def _config(group: int, attrs: bytes, seq: int) -> bytes:
    body = struct.pack("BBH", socket.AF_UNSPEC, 0, socket.htons(group)) + attrs
    return struct.pack("IHHII", 16 + len(body), (_NFNL_SUBSYS_ULOG << 8) | _NFULNL_MSG_CONFIG,
                       _NLM_F_REQUEST | _NLM_F_ACK, seq, 0) + body


def _check_ack(reply: bytes, what: str) -> None:
    (kind,) = struct.unpack_from("H", reply, 4)
    if kind == _NLMSG_ERROR:
        (code,) = struct.unpack_from("i", reply, 16)
        if code:
            raise OSError(-code, f"nfnetlink_log {what}: {errno.errorcode.get(-code, code)}")


class NflogTap:
    """What a robot sent out of ``ifname``, before its sender-side shaping (module docstring).

    Adds the ``rune_capture`` nft table to the namespace (``close`` removes it); the packets
    are bare IP (``LINKTYPE_RAW``)."""

    def __init__(self, netns: Netns, ifname: str, snaplen: int,
                 clock: Callable[[], int] = time.time_ns) -> None:
        self.netns, self.snaplen, self.clock = netns, snaplen, clock
        with entered_netns(netns.path):
            sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, _NETLINK_NETFILTER)
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUF, RCVBUF_BYTES)
            sock.bind((0, 0))
            steps = [
                (nla(_NFULA_CFG_CMD, bytes([_NFULNL_CFG_CMD_BIND])), "bind"),
                (nla(_NFULA_CFG_MODE, struct.pack(">IBB", snaplen, _NFULNL_COPY_PACKET, 0)),
                 "copy mode"),
                (nla(_NFULA_CFG_QTHRESH, struct.pack(">I", 1)), "queue threshold"),
            ]
            for seq, (attrs, what) in enumerate(steps, start=1):
                sock.send(_config(NFLOG_GROUP, attrs, seq))
                _check_ack(sock.recv(4096), what)
            netns.run(["nft", "-f", "-"], sent_rule(ifname, snaplen), True)
            sock.setblocking(False)
        except Exception:
            sock.close()
            raise
        self.sock = kept_high(sock)

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> list[tuple[int, bytes, int]]:
        out = []
        while True:
            try:
                buffer = self.sock.recv(1 << 20)
            except BlockingIOError:
                return out
            now = self.clock()
            offset = 0
            while offset + 16 <= len(buffer):
                length, kind = struct.unpack_from("IH", buffer, offset)
                if length < 16:
                    break
                if kind == (_NFNL_SUBSYS_ULOG << 8) | _NFULNL_MSG_PACKET:
                    payload = _payload(buffer[offset + 20 : offset + length])
                    if payload is not None:
                        out.append((now, payload, _ip_length(payload)))
                offset += (length + 3) & ~3

    def close(self) -> None:
        self.sock.close()
        if self.netns.in_place():  # a container gone takes the table with it
            self.netns.run(["nft", "-f", "-"], f"delete table inet {NFT_TABLE}\n", False)


def _payload(attrs: bytes) -> bytes | None:
    offset = 0
    while offset + 4 <= len(attrs):
        length, kind = struct.unpack_from("HH", attrs, offset)
        if length < 4:
            return None
        if kind & 0x3FFF == _NFULA_PAYLOAD:
            return attrs[offset + 4 : offset + length]
        offset += (length + 3) & ~3
    return None


def _ip_length(packet: bytes) -> int:
    """The packet's own length from its IP header (nflog copies only the snap length)."""
    if packet and packet[0] >> 4 == 4 and len(packet) >= 4:
        return int.from_bytes(packet[2:4], "big")
    if packet and packet[0] >> 4 == 6 and len(packet) >= 6:
        return 40 + int.from_bytes(packet[4:6], "big")
    return len(packet)


def open_taps(shaper: object, node_id: str, netns: Netns, ifname: str, kinds: Sequence[str],
              snaplen: int) -> list[tuple[str, Tap, int]]:
    """A robot's taps, ``(kind, tap, link type)`` for each of ``kinds`` (``sent``,
    ``delivered``), where ``shaper`` (the run's backend) leaves the packets unshaped and
    shaped (module docstring); on a failure none is left open."""
    from channel.capture.pcapng import LINKTYPE_ETHERNET, LINKTYPE_RAW
    from channel.shaper.medium import MediumShaper

    made: list[tuple[str, Tap, int]] = []
    try:
        for kind in kinds:
            if isinstance(shaper, MediumShaper):  # both on the robot's port, on the bridge
                port = shaper.port(node_id).name
                tap: Tap = PacketTap(shaper.bridge_netns, port, outgoing=(kind == "delivered"),
                                     snaplen=snaplen)
                made.append((kind, tap, LINKTYPE_ETHERNET))
            elif kind == "sent":
                made.append((kind, NflogTap(netns, ifname, snaplen), LINKTYPE_RAW))
            else:
                made.append((kind, PacketTap(netns, ifname, outgoing=False, snaplen=snaplen),
                             LINKTYPE_ETHERNET))
    except Exception:
        for _, tap, _ in made:
            tap.close()
        raise
    return made
