"""Backends with the kernel faked out: what each step sends, and what teardown undoes."""

from __future__ import annotations

import os

import numpy as np
import pytest
from fakes import FakeNetns, FakeRtnl
from pyroute2.netlink.rtnl.tcmsg import tcmsg
from recording_shaper import RecordingShaper

from channel.deltaq import NO_LINK, DeltaQ, DeltaQMatrix
from channel.shaper import (
    BACKENDS,
    NetemShaper,
    NfqueueShaper,
    Shaper,
    ShaperError,
    choose_backend,
)
from channel.shaper.netlink import RTM_DELQDISC, RTM_NEWQDISC, RTM_NEWTCLASS, Request
from channel.shaper.wire import ENTRY

PEERS = {f"r{i}": f"10.0.0.{i}" for i in range(2, 6)}


def flags_of(request: Request) -> int:
    msg = tcmsg(request.message)
    msg.decode()
    return msg["header"]["flags"]


class FakeScheduler:
    def __init__(self) -> None:
        self.updates: list[tuple[int, list[tuple[bytes, int, int, int]]]] = []
        self.slots: set[int] = set()
        self.fenced = 0
        self.gone = False

    def attach(self, slot: int, netns: str, queue_num: int) -> None:
        self.slots.add(slot)

    def detach(self, slot: int) -> None:
        self.slots.remove(slot)

    def update(self, slot: int, entries: bytes, count: int) -> None:
        rows = list(ENTRY.iter_unpack(entries))
        assert len(rows) == count
        self.updates.append((slot, rows))

    def update_many(self, slots: np.ndarray, ips: np.ndarray, rows: np.ndarray) -> None:
        (slot,) = set(slots.tolist())  # these tests attach one sender
        entries = [
            (bytes(ip).ljust(4, b"\0"), int(r[4]), int(r[2]), int(r[3]))
            for ip, r in zip(ips, rows, strict=True)
        ]
        self.updates.append((slot, entries))

    def fence(self, timeout_s: float) -> None:
        self.fenced += 1

    def check_alive(self) -> None:
        if self.gone:
            raise ShaperError("scheduler gone")

    def close(self) -> None:
        pass


def dq(delay: float = 10.0, loss: float = 0.0, bw: float = 2e6) -> DeltaQ:
    return DeltaQ(loss=loss, delay_ms=delay, jitter_ms=0.0, bandwidth_bps=bw)


class Runs:
    """The commands run in the sender's namespace, as (argv, input), with its path."""

    def __init__(self, netns: FakeNetns) -> None:
        self.netns = netns

    @property
    def calls(self) -> list[tuple[str, list[str], str | None]]:
        return [(self.netns.path, argv, input) for argv, input in self.netns.calls]


def make(kind: type) -> tuple[Shaper, FakeRtnl, Runs, FakeScheduler]:
    netns, sched = FakeNetns(f"/proc/{os.getpid()}/ns/net"), FakeScheduler()
    shaper = NfqueueShaper(scheduler=lambda: sched) if kind is NfqueueShaper else kind()
    shaper.attach("r1", netns, "eth1", PEERS)
    return shaper, netns.rtnl_socket, Runs(netns), sched


def matrix(nodes, loss, delay, jitter, bw, linked=None) -> DeltaQMatrix:
    linked = np.ones(np.shape(loss), dtype=bool) if linked is None else linked
    return DeltaQMatrix(tuple(nodes), loss, delay, jitter, bw, linked)


def msg_types(batch: list[Request]) -> list[int]:
    out = []
    for r in batch:
        m = tcmsg(r.message)
        m.decode()
        out.append(m["header"]["type"])
    return out


def test_netem_attach_builds_cut_pairs_in_the_right_netns() -> None:
    _, rtnl, runner, _ = make(NetemShaper)
    assert runner.calls[0][0] == f"/proc/{os.getpid()}/ns/net"
    assert "@peers" in (runner.calls[0][2] or "")
    root, classes, leaves = rtnl.batches
    assert msg_types(root) == [RTM_NEWQDISC]
    assert msg_types(classes) == [RTM_NEWTCLASS] * 4
    m = tcmsg(leaves[0].message)
    m.decode()
    assert m.get_attr("TCA_OPTIONS")["loss"] == 0xFFFFFFFF  # nothing passes before apply


def test_netem_step_sends_only_changed_pairs_in_one_batch() -> None:
    shaper, rtnl, _, _ = make(NetemShaper)
    row = {p: dq() for p in PEERS}
    assert shaper.apply("r1", row) == 4
    assert len(rtnl.batches[-1]) == 8  # rate + leaf per pair (rates changed from the cut minimum)
    row["r3"] = dq(delay=30.0)
    before = len(rtnl.batches)
    assert shaper.apply("r1", row) == 1
    assert len(rtnl.batches) == before + 1
    (leaf,) = rtnl.batches[-1]  # same rate: only the netem leaf changes
    m = tcmsg(leaf.message)
    m.decode()
    assert m.get_attr("TCA_OPTIONS")["delay"] * 64 == 30_000_000
    assert shaper.apply("r1", row) == 0
    assert len(rtnl.batches) == before + 1


def test_netem_cut_pair_gets_total_loss() -> None:
    shaper, rtnl, _, _ = make(NetemShaper)
    shaper.apply("r1", {p: dq() for p in PEERS})
    shaper.apply("r1", {"r2": NO_LINK})
    leaves = [r for r in rtnl.batches[-1] if msg_types([r]) == [RTM_NEWQDISC]]
    m = tcmsg(leaves[0].message)
    m.decode()
    assert m.get_attr("TCA_OPTIONS")["loss"] == 0xFFFFFFFF


def test_nfqueue_step_is_a_table_update_unless_the_rate_changes() -> None:
    shaper, rtnl, runner, sched = make(NfqueueShaper)
    (batch, what), = runner.netns.nfnetlink_sent  # the queue rule, no iptables fork
    assert "NFQUEUE" in what and b"NFQUEUE" in batch
    assert not any(call[1][0] == "iptables" for call in runner.calls)
    row = {p: dq() for p in PEERS}
    shaper.apply("r1", row)
    slot, rows = sched.updates[-1]
    assert {r[0] for r in rows} == {bytes([10, 0, 0, i]) for i in range(2, 6)}
    assert all(r[2] == 10_000 for r in rows)
    netlink_before = len(rtnl.batches)
    row["r4"] = dq(delay=50.0, loss=0.1)
    assert shaper.apply("r1", row) == 1
    assert len(rtnl.batches) == netlink_before  # delay/loss live in user space
    assert sched.updates[-1] == (slot, [(bytes([10, 0, 0, 4]), 100_000, 50_000, 0)])
    row["r4"] = dq(delay=50.0, loss=0.1, bw=5e6)
    shaper.apply("r1", row)
    assert msg_types(rtnl.batches[-1]) == [RTM_NEWTCLASS]
    shaper.apply("r1", {"r4": NO_LINK})  # a cut leaves HTB alone
    assert len(rtnl.batches) == netlink_before + 1


def test_nfqueue_step_fails_once_the_scheduler_is_gone_even_with_nothing_to_change() -> None:
    shaper, _, _, sched = make(NfqueueShaper)
    row = {p: dq() for p in PEERS}
    shaper.apply("r1", row)
    assert shaper.apply("r1", row) == 0
    sched.gone = True
    with pytest.raises(ShaperError, match="scheduler gone"):
        shaper.apply("r1", row)  # nothing changed, and still the step fails
    names = list(PEERS)
    zeros = np.zeros((1 + len(names), 1 + len(names)))
    with pytest.raises(ShaperError, match="scheduler gone"):
        shaper.apply_matrix(matrix(["r1", *names], zeros, zeros, zeros, zeros + 1e6))


def test_teardown_undoes_everything_in_reverse() -> None:
    shaper, rtnl, runner, sched = make(NfqueueShaper)
    shaper.close()
    assert rtnl.closed and not sched.slots
    msg = tcmsg(rtnl.batches[-1][0].message)
    msg.decode()
    assert msg["header"]["type"] == RTM_DELQDISC
    inputs = [c[2] or "" for c in runner.calls]
    # the queue chain (and the rule nfnetlink appended to it) is in the shaper's own table,
    # so deleting the table, last, undoes it too
    assert any("add chain inet rune_shaper to_scheduler" in i for i in inputs)
    assert inputs[-1] == "delete table inet rune_shaper\n"


def test_when_the_namespaces_go_with_their_containers_only_this_side_is_undone() -> None:
    shaper, rtnl, runner, sched = make(NfqueueShaper)
    attached = len(runner.calls)
    batches = len(rtnl.batches)
    shaper.close(namespaces_going=True)
    assert rtnl.closed and not sched.slots  # the socket and the scheduler's slot: ours
    assert len(runner.calls) == attached, "no command in the namespace"
    assert len(rtnl.batches) == batches, "no qdisc deleted"
    assert shaper.attached() == []


def test_unknown_node_and_double_attach_are_errors() -> None:
    shaper, _, _, _ = make(NetemShaper)
    with pytest.raises(ShaperError, match="r9 is not attached"):
        shaper.apply("r9", {})
    with pytest.raises(ShaperError, match="already attached"):
        shaper.attach("r1", FakeNetns("/proc/1/ns/net"), "eth1", PEERS)
    with pytest.raises(ShaperError, match="zz"):
        shaper.apply("r1", {"zz": dq()})


def test_registry_lists_names_and_a_setting_forces_the_backend() -> None:
    assert {"netem", "nfqueue"} <= set(BACKENDS.names())
    with pytest.raises(ValueError, match=r"known: .*netem"):
        BACKENDS.create("netme")
    assert choose_backend("nfqueue", probe=lambda: "netem") == "nfqueue"
    assert choose_backend("auto", probe=lambda: "netem") == "netem"
    with pytest.raises(ValueError, match="netme"):
        choose_backend("netme", probe=lambda: "netem")


def test_recording_shaper_runs_the_same_diff() -> None:
    shaper = RecordingShaper()
    shaper.attach("r1", FakeNetns("/run/netns/x"), "eth1", PEERS)
    assert shaper.apply("r1", {p: dq() for p in PEERS}) == 4
    assert shaper.apply("r1", {"r2": dq(delay=10.04)}) == 0
    assert shaper.apply("r1", {"r2": dq(delay=11.0)}) == 1
    assert shaper.log[-1][1]["r2"].delay_us == 11_000
    assert isinstance(shaper, Shaper)


def test_apply_matrix_programs_only_changed_pairs_of_attached_senders() -> None:
    shaper, _, _, sched = make(NfqueueShaper)
    nodes = ["r1", "r2", "r3", "r4", "r5", "mapmanager"]
    n = len(nodes)
    loss = np.zeros((n, n))
    delay = np.full((n, n), 10.0)
    jitter = np.zeros((n, n))
    bw = np.full((n, n), 2e6)
    assert shaper.apply_matrix(matrix(nodes, loss, delay, jitter, bw)) == 4  # only r1 attached
    assert shaper.apply_matrix(matrix(nodes, loss, delay + 0.01, jitter, bw)) == 0  # < quantum
    delay[0, 2] = 30.0  # r1 → r3
    delay[1, 0] = 99.0  # r2 → r1: r2 is not attached here
    assert shaper.apply_matrix(matrix(nodes, loss, delay, jitter, bw)) == 1
    assert sched.updates[-1][1] == [(bytes([10, 0, 0, 3]), 0, 30_000, 0)]
    linked = np.ones((n, n), dtype=bool)
    linked[0, 3] = False
    assert shaper.apply_matrix(matrix(nodes, loss, delay, jitter, bw, linked)) == 1
    assert shaper.applied("r1")["r4"].cut
    with pytest.raises(ShaperError, match="missing"):
        shaper.apply_matrix(matrix(["r1", "r2"], loss[:2, :2], delay[:2, :2], jitter[:2, :2],
                                   bw[:2, :2]))


def test_matrix_and_mapping_paths_agree() -> None:
    a, _, _, _ = make(NetemShaper)
    b, _, _, _ = make(NetemShaper)
    rng = np.random.default_rng(3)
    nodes = ["r1", *PEERS]
    n = len(nodes)
    loss, delay, jitter, bw = (
        rng.random((n, n)) * 0.2,
        rng.random((n, n)) * 50,
        rng.random((n, n)),
        rng.random((n, n)) * 5e7,
    )
    a.apply_matrix(matrix(nodes, loss, delay, jitter, bw))
    b.apply(
        "r1",
        {
            p: DeltaQ(loss[0, j], delay[0, j], jitter[0, j], bw[0, j])
            for j, p in enumerate(nodes)
            if j
        },
    )
    assert a.applied("r1") == b.applied("r1")


def test_recording_shaper_matrix_path_matches_the_kernel_backends() -> None:
    rec = RecordingShaper()
    rec.attach("r1", FakeNetns("/run/netns/x"), "eth1", PEERS)
    kernel, _, _, _ = make(NetemShaper)
    nodes = ["r1", *PEERS]
    rng = np.random.default_rng(5)
    arrays = [rng.random((5, 5)) * s for s in (0.3, 40.0, 3.0, 5e7)]
    assert rec.apply_matrix(matrix(nodes, *arrays)) == kernel.apply_matrix(
        matrix(nodes, *arrays)) == 4
    assert rec.applied["r1"] == kernel.applied("r1")


def test_steps_over_the_links_apply_what_a_whole_step_would() -> None:
    """After the first whole step, apply_matrix finds each step's changes over the links only
    (LinkChanges); step after step, with pairs linking and unlinking, a one-row apply and a
    sender attached and then detached on the way, what is applied is the whole matrix's
    quantisation and the count is the pairs that changed."""
    from channel.shaper.base import quantise_step
    from channel.shaper.batch import from_row

    shaper, _, _, _ = make(NetemShaper)
    nodes = ["r1", *PEERS]
    n = len(nodes)
    rng = np.random.default_rng(11)
    loss, delay, jitter, bw = (rng.random((n, n)) * 0.2, rng.random((n, n)) * 50,
                               rng.random((n, n)), rng.random((n, n)) * 5e7)
    linked = rng.random((n, n)) > 0.4
    before = {"r1": shaper.applied("r1")}  # every pair CUT
    for step in range(30):
        if step == 10:  # a second sender: the next step compares every pair again
            shaper.attach("r2", FakeNetns("/run/netns/r2"), "eth1",
                          {p: f"10.0.1.{k}" for k, p in enumerate(nodes) if p != "r2"})
            before["r2"] = shaper.applied("r2")
        if step == 15:  # a sender leaves: the others keep stepping over the links
            shaper.detach("r2")
            del before["r2"]
        if step == 20:  # a one-row apply between steps
            shaper.apply("r1", {"r3": dq(delay=77.0)})
            before["r1"]["r3"] = shaper.applied("r1")["r3"]
        moved = rng.random((n, n)) < 0.3
        linked = np.where(moved, rng.random((n, n)) > 0.4, linked)
        delay = np.where(moved, rng.random((n, n)) * 50, delay)
        loss = np.where(moved, rng.random((n, n)) * 0.2, loss)
        step_matrix = matrix(nodes, loss, delay, jitter, bw, linked)
        count = shaper.apply_matrix(step_matrix)
        q = quantise_step(step_matrix)
        changed = 0
        for sender, peers in before.items():
            applied = shaper.applied(sender)
            i = nodes.index(sender)
            for p in peers:
                assert applied[p] == from_row(q[i, nodes.index(p)]), (step, sender, p)
                changed += applied[p] != peers[p]
                peers[p] = applied[p]
        assert count == changed, step
