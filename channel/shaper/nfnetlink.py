"""The nfqueue backend's queue rule as one nf_tables message, sent over nfnetlink in-process.

This kernel has ``xt_NFQUEUE`` but not nft's own ``queue`` expression, and the nft tool can
list an xtables target but not write one; iptables-nft writes it as an nf_tables rule whose one
expression is ``target NFQUEUE rev 3`` (``nft_compat``). This module writes the same
expression, into a chain of the shaper's own table, in one batch (begin, new rule, end) on a
``NETLINK_NETFILTER`` socket opened in the sender's namespace: no fork of iptables per robot,
and the rule goes with the table when the shaper deletes it. The layouts are those of
``linux/netfilter/nf_tables.h``, ``nfnetlink.h`` and ``xt_NFQUEUE.h``.
"""

from __future__ import annotations

import errno
import socket
import struct

from channel.shaper.netlink import (
    _NLMSGHDR,
    NETLINK_EXT_ACK,
    NLM_F_ACK,
    NLM_F_CREATE,
    NLM_F_REQUEST,
    NLMSG_ERROR,
    SOL_NETLINK,
    NetlinkError,
    kept_high,
    nla,
    replies,
)

NETLINK_NETFILTER = 12
NFNL_SUBSYS_NFTABLES = 10
NFNL_MSG_BATCH_BEGIN = 0x10
NFNL_MSG_BATCH_END = 0x11
NFT_MSG_NEWRULE = 6
NFT_MSG_NEWSETELEM = 12
NFT_MSG_DELSETELEM = 14
NLM_F_APPEND = 0x800
NLA_F_NESTED = 0x8000
NFPROTO = {"inet": 1, "ip": 2, "bridge": 7}
NFTA_SET_ELEM_LIST_TABLE, NFTA_SET_ELEM_LIST_SET, NFTA_SET_ELEM_LIST_ELEMENTS = 1, 2, 3
NFTA_SET_ELEM_KEY = 1
NFTA_DATA_VALUE = 1
IFNAMSIZ = 16
NFTA_RULE_TABLE, NFTA_RULE_CHAIN, NFTA_RULE_EXPRESSIONS = 1, 2, 4
NFTA_LIST_ELEM = 1
NFTA_EXPR_NAME, NFTA_EXPR_DATA = 1, 2
NFTA_TARGET_NAME, NFTA_TARGET_REV, NFTA_TARGET_INFO = 1, 2, 3
#: ``struct xt_NFQ_info_v3`` (queuenum, queues_total, flags), padded to XT_ALIGN (8 bytes)
_NFQ_INFO_V3 = struct.Struct("=HHHxx")
_NFGENMSG = struct.Struct("=BBH")  # family, version, res_id (big-endian)
RULE_SEQ = 2  # begin, rule, end: the rule is the one message acked


def _message(kind: int, flags: int, seq: int, family: int, res_id: int, attrs: bytes) -> bytes:
    body = _NFGENMSG.pack(family, 0, socket.htons(res_id)) + attrs
    return _NLMSGHDR.pack(_NLMSGHDR.size + len(body), kind, flags, seq, 0) + body


def _string(value: str) -> bytes:
    return value.encode() + b"\0"


def queue_rule(family: str, table: str, chain: str, queue_num: int) -> bytes:
    """The batch that appends ``queue num <queue_num>`` (xtables' NFQUEUE target, revision 3,
    one queue, no bypass) to ``chain`` of ``family table``."""
    if not 0 <= queue_num <= 0xFFFF:
        raise ValueError(f"NFQUEUE queue number must be 0-65535, not {queue_num}")
    target = (nla(NFTA_TARGET_NAME, _string("NFQUEUE"))
              + nla(NFTA_TARGET_REV, struct.pack("!I", 3))
              + nla(NFTA_TARGET_INFO, _NFQ_INFO_V3.pack(queue_num, 1, 0)))
    expression = nla(NFTA_EXPR_NAME, _string("target")) + nla(NFTA_EXPR_DATA | NLA_F_NESTED,
                                                              target)
    rule = (nla(NFTA_RULE_TABLE, _string(table)) + nla(NFTA_RULE_CHAIN, _string(chain))
            + nla(NFTA_RULE_EXPRESSIONS | NLA_F_NESTED,
                  nla(NFTA_LIST_ELEM | NLA_F_NESTED, expression)))
    return b"".join((
        _message(NFNL_MSG_BATCH_BEGIN, NLM_F_REQUEST, 1, 0, NFNL_SUBSYS_NFTABLES, b""),
        _message((NFNL_SUBSYS_NFTABLES << 8) | NFT_MSG_NEWRULE,
                 NLM_F_REQUEST | NLM_F_CREATE | NLM_F_APPEND | NLM_F_ACK, RULE_SEQ,
                 NFPROTO[family], 0, rule),
        _message(NFNL_MSG_BATCH_END, NLM_F_REQUEST, 3, 0, NFNL_SUBSYS_NFTABLES, b""),
    ))


def ifname_key(*names: str) -> bytes:
    """A set key of type ``ifname . ifname …``: each name in its IFNAMSIZ bytes, zero-padded."""
    out = b""
    for name in names:
        raw = name.encode()
        if not 0 < len(raw) < IFNAMSIZ:
            raise ValueError(f"not an interface name: {name!r}")
        out += raw.ljust(IFNAMSIZ, b"\0")
    return out


#: Elements per message: a netlink attribute holds at most 64 KiB (44 bytes an element here).
ELEMENTS_PER_MESSAGE = 1024


def set_elements(family: str, table: str, set_name: str, keys: list[bytes],
                 add: bool) -> tuple[bytes, int]:
    """The batch that adds (or deletes) ``keys`` to (from) ``set_name`` of ``family table``,
    and the sequence number of its last message (``send``'s ``last``): what ``nft add
    element`` does, without parsing a script (the per-receiver medium's connected pairs change
    every step; through libnftables that was 12 ms a step at 100 robots)."""
    kind = NFT_MSG_NEWSETELEM if add else NFT_MSG_DELSETELEM
    flags = NLM_F_REQUEST | NLM_F_ACK | (NLM_F_CREATE if add else 0)
    messages = []
    seq = RULE_SEQ - 1
    for start in range(0, len(keys), ELEMENTS_PER_MESSAGE):
        elements = b"".join(
            nla(NFTA_LIST_ELEM | NLA_F_NESTED,
                nla(NFTA_SET_ELEM_KEY | NLA_F_NESTED, nla(NFTA_DATA_VALUE, key)))
            for key in keys[start : start + ELEMENTS_PER_MESSAGE])
        attrs = (nla(NFTA_SET_ELEM_LIST_TABLE, _string(table))
                 + nla(NFTA_SET_ELEM_LIST_SET, _string(set_name))
                 + nla(NFTA_SET_ELEM_LIST_ELEMENTS | NLA_F_NESTED, elements))
        seq += 1
        messages.append(_message((NFNL_SUBSYS_NFTABLES << 8) | kind, flags, seq,
                                 NFPROTO[family], 0, attrs))
    return b"".join((
        _message(NFNL_MSG_BATCH_BEGIN, NLM_F_REQUEST, 1, 0, NFNL_SUBSYS_NFTABLES, b""),
        *messages,
        _message(NFNL_MSG_BATCH_END, NLM_F_REQUEST, seq + 1, 0, NFNL_SUBSYS_NFTABLES, b""),
    )), seq


def send(batch: bytes, what: str, timeout_s: float = 5.0, last: int = RULE_SEQ) -> None:
    """Send ``batch`` (acked messages numbered from :data:`RULE_SEQ` to ``last``: a rule, or a
    set's elements) on a new NETLINK_NETFILTER socket in the calling thread's namespace;
    NetlinkError if the kernel refused it."""
    sock = NfnlSocket.open(timeout_s)
    try:
        sock.send(batch, what, last)
    finally:
        sock.close()


class NfnlSocket:
    """A NETLINK_NETFILTER socket (in the namespace it was made in), kept for a per-step
    caller: closing one costs the kernel an RCU grace period, about 6 ms here."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock

    @classmethod
    def open(cls, timeout_s: float = 5.0) -> NfnlSocket:
        sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, NETLINK_NETFILTER)
        try:
            sock.setsockopt(SOL_NETLINK, NETLINK_EXT_ACK, 1)
            sock.settimeout(timeout_s)
            sock.bind((0, 0))
        except OSError:
            sock.close()
            raise
        return cls(kept_high(sock))

    def close(self) -> None:
        self._sock.close()

    def send(self, batch: bytes, what: str, last: int = RULE_SEQ) -> None:
        """Send ``batch`` and wait for the ack of its message ``last``; NetlinkError if the
        kernel refused any of it."""
        try:
            self._sock.sendall(batch)
            while True:
                for reply in replies(self._sock.recv(1 << 16)):
                    if reply.code:
                        raise reply.error(what)
                    if reply.kind == NLMSG_ERROR and reply.seq == last:
                        return
        except TimeoutError as err:
            raise NetlinkError(errno.ETIMEDOUT, what, "no answer from nf_tables") from err
