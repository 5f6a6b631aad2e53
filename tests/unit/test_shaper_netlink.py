"""Hand-packed tc messages, decoded with pyroute2's own parser to check every field."""

from __future__ import annotations

import pytest
from pyroute2.netlink.rtnl.tcmsg import tcmsg

from channel.shaper import netlink as nl


def decode(message: bytes) -> tcmsg:
    msg = tcmsg(message)
    msg.decode()
    assert msg["header"]["length"] == len(message)
    return msg


def test_htb_class_carries_rate_burst_and_quantum() -> None:
    msg = decode(nl.htb_class(7, 0x10005, 2_000_000, 1850, 25_000, create=False))
    assert (msg["index"], msg["handle"], msg["parent"]) == (7, 0x10005, 0x10000)
    assert msg["header"]["type"] == nl.RTM_NEWTCLASS
    assert not msg["header"]["flags"] & nl.NLM_F_CREATE  # change, never add
    parms = msg.get_attr("TCA_OPTIONS").get_attr("TCA_HTB_PARMS")
    assert parms["rate"] == parms["ceil"] == 250_000  # bytes/s
    # buffer in 64 ns ticks: 1850 B at 250 kB/s = 7.4 ms
    assert parms["buffer"] * 64 / 1e9 == pytest.approx(1850 / 250_000, rel=1e-3)
    assert parms["quantum"] == 25_000


def test_htb_class_add_is_exclusive_create() -> None:
    flags = decode(nl.htb_class(1, 0x10001, 8_000, 1601, 1514, create=True))["header"]["flags"]
    assert flags & nl.NLM_F_CREATE and flags & nl.NLM_F_EXCL and flags & nl.NLM_F_ACK


def test_fast_rates_use_the_64_bit_attributes() -> None:
    raw = nl.htb_class(1, 0x10001, 40_000_000_000, 10_000, 200_000, create=False)
    assert raw.count(b"\x0c\x00\x06\x00") == 1  # TCA_HTB_RATE64, 12 bytes
    parms = decode(raw).get_attr("TCA_OPTIONS").get_attr("TCA_HTB_PARMS")
    assert parms["rate"] == nl.U32_MAX


def test_netem_leaf_carries_delay_jitter_loss_and_limit() -> None:
    raw = nl.netem_qdisc(
        3, 0x1005 << 16, 0x10005, delay_us=20_000, jitter_us=1_500,
        loss_u32=nl.loss_to_u32(0.1), limit=4321, create=False,
    )  # fmt: skip
    msg = decode(raw)
    opts = msg.get_attr("TCA_OPTIONS")
    assert opts["delay"] * 64 == 20_000_000
    assert opts["jitter"] * 64 == pytest.approx(1_500_000, abs=64)
    assert opts["limit"] == 4321
    assert opts["loss"] / nl.U32_MAX == pytest.approx(0.1)  # a probability, not 0.1 %
    assert (msg["handle"], msg["parent"]) == (0x1005 << 16, 0x10005)


def test_loss_conversion_saturates_at_all() -> None:
    assert nl.loss_to_u32(1.0) == nl.U32_MAX
    assert nl.loss_to_u32(0.0) == 0


def test_root_htb_qdisc_sends_unclassified_traffic_direct() -> None:
    msg = decode(nl.htb_qdisc_add(4))
    init = msg.get_attr("TCA_OPTIONS").get_attr("TCA_HTB_INIT")
    assert init["defcls"] == 0 and init["version"] == 3
    assert msg["parent"] == nl.TC_H_ROOT


class _FakeSock:
    """Answers each request with an ack carrying the errno of ``codes`` in order."""

    def __init__(self, codes: list[int]) -> None:
        self.codes = codes
        self.sent = b""

    def sendall(self, data: bytes) -> None:
        self.sent = data

    def recv(self, size: int) -> bytes:
        out, offset = b"", 0
        for code in self.codes:
            length, _, _, seq, _ = nl._NLMSGHDR.unpack_from(self.sent, offset)
            offset += length
            body = nl.struct.pack("=i", -code) + self.sent[offset - length : offset - length + 16]
            out += nl._NLMSGHDR.pack(16 + len(body), nl.NLMSG_ERROR, 0, seq, 0) + body
        return out


def test_transact_numbers_messages_and_reports_the_failing_one() -> None:
    sock = _FakeSock([0, 22, 0])
    rtnl = nl.RtnlSocket(sock)  # type: ignore[arg-type]
    reqs = [nl.Request(nl.root_qdisc_delete(1), f"request {i}") for i in range(3)]
    with pytest.raises(nl.NetlinkError, match="request 1"):
        rtnl.transact(reqs)
    seqs = [nl._NLMSGHDR.unpack_from(sock.sent, 36 * i)[3] for i in range(3)]
    assert seqs == [1, 2, 3]
    sock.codes = [2, 0, 0]
    rtnl.transact(reqs, ignore=frozenset({2}))  # ENOENT tolerated


def test_a_large_set_update_is_split_into_messages_the_kernel_can_take() -> None:
    import struct

    from channel.shaper import nfnetlink

    keys = [nfnetlink.ifname_key(f"veth{i:04d}", "veth9999") for i in range(2500)]
    batch, last = nfnetlink.set_elements("bridge", "rune_medium_br0", "live", keys, add=True)
    offset, seqs = 0, []
    while offset < len(batch):
        length, kind, _, seq, _ = struct.unpack_from("=IHHII", batch, offset)
        assert length < 1 << 16
        seqs.append((kind, seq))
        offset += length
    new = (nfnetlink.NFNL_SUBSYS_NFTABLES << 8) | nfnetlink.NFT_MSG_NEWSETELEM
    assert [k for k, _ in seqs] == [nfnetlink.NFNL_MSG_BATCH_BEGIN, new, new, new,
                                     nfnetlink.NFNL_MSG_BATCH_END]
    assert last == seqs[-2][1] == nfnetlink.RULE_SEQ + 2  # 1024 + 1024 + 452 elements
    assert len(keys[0]) == 32  # ifname . ifname: two IFNAMSIZ fields
    with pytest.raises(ValueError):
        nfnetlink.ifname_key("a-name-far-too-long")


def test_a_link_reply_gives_its_mac_and_the_id_of_its_peers_namespace() -> None:
    """RTM_NEWLINK's attributes, packed as the kernel sends them (pyroute2's encoder)."""
    from pyroute2.netlink.rtnl.ifinfmsg import ifinfmsg

    from channel.shaper.netlink import _parse_link

    msg = ifinfmsg()
    msg["index"] = 19
    msg["attrs"] = [("IFLA_IFNAME", "eth0"), ("IFLA_ADDRESS", "02:42:0a:58:00:0a"),
                    ("IFLA_LINK", 20), ("IFLA_LINK_NETNSID", 3)]
    msg.encode()
    link = _parse_link(19, bytes(msg.data[32:msg["header"]["length"]]))
    assert (link.name, link.address, link.peer, link.peer_netnsid, link.master) == \
        ("eth0", "02:42:0a:58:00:0a", 20, 3, 0)
    msg["attrs"] = [("IFLA_IFNAME", "lo")]
    msg.encode()
    assert _parse_link(1, bytes(msg.data[32:msg["header"]["length"]])).peer_netnsid == -1


def test_each_robot_of_a_run_has_its_own_vni_and_runs_differ() -> None:
    import pytest

    from channel.shaper.base import ShaperError
    from channel.shaper.span import MAX_ROBOTS, VNI_FIRST, span_vni

    vnis = [span_vni("e1a2b3c4", i) for i in range(MAX_ROBOTS)]
    assert len(set(vnis)) == MAX_ROBOTS
    assert all(VNI_FIRST <= v < 1 << 24 for v in vnis)
    assert vnis[1] - vnis[0] == 1  # a base plus the robot's place
    assert span_vni("e1a2b3c4", 0) == vnis[0]  # the same run, the same VNIs
    others = {span_vni(f"e{k:08x}", 0) for k in range(50)}
    assert len(others) == 50  # each run its own block
    with pytest.raises(ShaperError, match="at most 1024 robots"):
        span_vni("e1a2b3c4", MAX_ROBOTS)
