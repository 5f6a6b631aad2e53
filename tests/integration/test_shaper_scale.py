"""Kernel tier at scale: every ordered pair of 40 namespaces, after steps that cut and relink.

The bug this guards (50-robot run: 1,058 of 2,450 connected pairs never delivered): Linux has
one ARP table for all namespaces, whose hard limit (``gc_thresh3``, 1,024 by default) is far
below n·(n−1) entries; past it the kernel drops the packets the shaper passed, before any
qdisc (``neighbours.py``). 40 namespaces make 1,560 pairs, 1,248 of them linked at the end.
The test starts from the kernel's default thresholds (restored afterwards, never below what
they were) so it exercises the shaper's own raising, and counts datagrams per ordered pair:
a linked loss-0 pair must deliver nearly all of them, a cut pair none.

``.venv/bin/pytest -s -m root tests/integration/test_shaper_scale.py`` prints the counts.
"""

from __future__ import annotations

import select
import socket
import threading
import time
import uuid
from collections.abc import Iterator

import measure as m
import numpy as np
import pytest
from netnslab import NetnsLab

from channel.deltaq import DeltaQMatrix
from channel.shaper import NfqueueShaper, probe_backend
from channel.shaper.neighbours import KERNEL_DEFAULTS, SYSCTL, read_sysctl, write_sysctl

pytestmark = [pytest.mark.root, pytest.mark.usefixtures("root_user")]

N = 40
DATAGRAMS = 20
PORT = 9300


@pytest.fixture
def default_thresholds() -> Iterator[None]:
    """The kernel's default ARP-table limits for the test; afterwards never lower than before."""
    before = {k: read_sysctl(SYSCTL.format(k)) for k in KERNEL_DEFAULTS}
    for k in sorted(KERNEL_DEFAULTS):  # thresh2 first: keep thresh2 ≤ thresh3
        write_sysctl(SYSCTL.format(k), KERNEL_DEFAULTS[k])
    try:
        yield
    finally:
        for k in sorted(KERNEL_DEFAULTS, reverse=True):
            now = read_sysctl(SYSCTL.format(k))
            write_sysctl(SYSCTL.format(k), max(now, before[k]))


def link_steps(n: int) -> list[np.ndarray]:
    """Linked masks for three steps: some pairs start cut and link later, some the reverse."""
    i, j = np.indices((n, n))
    off = i != j
    first = off & ((i + j) % 5 > 1)
    second = off & ((i + 2 * j) % 5 != 0)
    last = off & ((i + j) % 5 != 1)
    return [first, second, last]


def apply_step(shaper: NfqueueShaper, names: list[str], linked: np.ndarray) -> int:
    shape = linked.shape
    return shaper.apply_matrix(DeltaQMatrix(
        tuple(names), np.zeros(shape), np.full(shape, 2.0), np.zeros(shape),
        np.full(shape, 10e6), linked,
    ))  # fmt: skip


class Receivers:
    """Counts datagrams per (sender, receiver) on every namespace's socket, on one thread."""

    def __init__(self, lab: NetnsLab) -> None:
        self.socks = [m.udp_socket(x.netns_path, x.ip, PORT) for x in lab.nodes]
        for sock in self.socks:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.got = np.zeros((len(self.socks), len(self.socks)), dtype=int)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select(self.socks, [], [], 0.05)
            for sock in readable:
                while True:
                    try:
                        data = sock.recv(2048, socket.MSG_DONTWAIT)
                    except BlockingIOError:
                        break
                    self.got[data[0], data[1]] += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for sock in self.socks:
            sock.close()


def send_every_pair(lab: NetnsLab) -> None:
    socks = [m.udp_socket(x.netns_path, x.ip, PORT + 1) for x in lab.nodes]
    try:
        for k in range(DATAGRAMS):
            for i, sock in enumerate(socks):
                for j, dst in enumerate(lab.nodes):
                    if i != j:
                        sock.sendto(bytes([i, j, k]) + b"x" * 61, (dst.ip, PORT))
            time.sleep(0.02)
    finally:
        for sock in socks:
            sock.close()


def test_every_linked_pair_of_many_namespaces_delivers(default_thresholds: None) -> None:
    if probe_backend() != "nfqueue":
        pytest.skip("the nfqueue backend is tested on kernels without sch_netem")
    with NetnsLab(f"ss{uuid.uuid4().hex[:5]}", N) as lab:
        shaper = NfqueueShaper()
        try:
            names = [x.name for x in lab.nodes]
            for me in lab.nodes:
                peers = {o.name: o.ip for o in lab.nodes if o is not me}
                shaper.attach(me.name, me.ns, me.ifname, peers)
            steps = link_steps(N)
            for linked in steps:
                apply_step(shaper, names, linked)
            shaper.flush(10.0)
            receivers = Receivers(lab)
            try:
                send_every_pair(lab)
                time.sleep(1.0)
            finally:
                receivers.close()
            stats = shaper.scheduler.stats()
        finally:
            shaper.close()
    linked, got = steps[-1], receivers.got
    relinked = linked & ~steps[0]
    dead = [(names[i], names[j]) for i, j in zip(*np.nonzero(linked & (got == 0)), strict=True)]
    short = linked & (got < DATAGRAMS - 2)
    unknown = sum(s["unknown"] for s in stats.values())
    print(f"\n{linked.sum()} linked pairs ({relinked.sum()} started cut): {len(dead)} dead, "
          f"{short.sum()} short of {DATAGRAMS - 2}/{DATAGRAMS}; cut pairs delivered "
          f"{got[~linked].sum()}; scheduler unknown {unknown}")  # fmt: skip
    assert not dead, f"{len(dead)} linked pairs delivered nothing, e.g. {dead[:5]}"
    assert short.sum() == 0
    assert got[~linked].sum() == 0
    assert unknown == 0
