"""The user-space delay line and its control protocol (no kernel, fake clock and packets)."""

from __future__ import annotations

import socket

import numpy as np
import pytest
from measure import binomial_acceptance

from channel.shaper.scheduler import DelayLine, Scheduler
from channel.shaper.wire import decode_update, encode_update

B = bytes([10, 0, 0, 2])
C = bytes([10, 0, 0, 3])


def line_with(loss_ppm: int = 0, delay_us: int = 20_000, jitter_us: int = 0) -> DelayLine:
    line = DelayLine(np.random.default_rng(7))
    line.add_slot(0)
    line.update(0, [(B, loss_ppm, delay_us, jitter_us)])
    return line


def test_delay_is_added_to_arrival_time() -> None:
    line = line_with(delay_us=20_000)
    assert line.admit(0, B, 5.0) == pytest.approx(5.020)


def test_loss_fraction_falls_in_the_binomial_interval() -> None:
    line = line_with(loss_ppm=100_000)
    n = 5000
    lost = sum(line.admit(0, B, i * 1e-3) is None for i in range(n))
    lo, hi = binomial_acceptance(n, 0.1)
    assert lo <= lost <= hi
    assert line.counters[0].dropped == lost


def test_cut_pair_and_unknown_destination_pass_nothing() -> None:
    line = line_with(loss_ppm=1_000_000)
    assert all(line.admit(0, B, float(i)) is None for i in range(100))
    assert line.admit(0, C, 0.0) is None
    assert line.counters[0].unknown == 1


def test_jitter_is_uniform_within_bounds() -> None:
    line = line_with(delay_us=20_000, jitter_us=5_000)
    delays = [line.admit(0, B, i * 0.02) - i * 0.02 for i in range(2000)]  # sparse: no FIFO hold
    assert 0.015 - 1e-9 <= min(delays) < 0.0155
    assert 0.0245 < max(delays) <= 0.025 + 1e-9
    assert np.std(delays) == pytest.approx(0.010 / np.sqrt(12), rel=0.1)


def test_dense_jittered_traffic_never_reorders_a_pair() -> None:
    line = line_with(delay_us=20_000, jitter_us=5_000)
    releases = [line.admit(0, B, i * 1e-4) for i in range(2000)]
    assert releases == sorted(releases)
    assert all(r - i * 1e-4 <= 0.025 + 1e-9 for i, r in enumerate(releases))


def test_update_changes_only_named_pairs_and_keeps_order() -> None:
    line = line_with(delay_us=50_000)
    line.update(0, [(C, 0, 1_000, 0)])
    first = line.admit(0, B, 0.0)
    line.update(0, [(B, 0, 1_000, 0)])  # shorter delay now: must not overtake the held one
    assert line.admit(0, B, 0.001) == first
    assert line.admit(0, C, 0.0) == pytest.approx(0.001)


def test_update_wire_round_trip_and_length_check() -> None:
    rows = [(B, 1000, 20_000, 300), (C, 1_000_000, 0, 0)]
    msg = encode_update(3, 77, rows)
    assert decode_update(msg) == (3, 77, rows)
    with pytest.raises(ValueError, match="slot 3"):
        decode_update(msg[:-1])


class _Packet:
    def __init__(self, dst: bytes) -> None:
        self.payload = bytes(16) + dst
        self.verdict: str | None = None

    def get_payload(self) -> bytes:
        return self.payload

    def accept(self) -> None:
        self.verdict = "accept"

    def drop(self) -> None:
        self.verdict = "drop"


def test_scheduler_holds_packets_until_release_and_answers_fences() -> None:
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    now = [100.0]
    sched = Scheduler(theirs, DelayLine(np.random.default_rng(1)), clock=lambda: now[0])
    sched.line.add_slot(0)
    assert sched.handle_control(encode_update(0, 1, [(B, 0, 20_000, 0), (C, 1_000_000, 0, 0)]))
    on_packet = sched._callback(0)
    held, cut = _Packet(B), _Packet(C)
    on_packet(held)
    on_packet(cut)
    assert cut.verdict == "drop" and held.verdict is None
    now[0] = 100.019
    sched.release_due()
    assert held.verdict is None
    now[0] = 100.0201
    sched.release_due()
    assert held.verdict == "accept"
    assert sched.handle_control(b"S" + (42).to_bytes(4, "big"))
    assert ours.recv(100) == b"s" + (42).to_bytes(4, "big")
    assert not sched.handle_control(b"")  # EOF ends the loop
    ours.close()
    theirs.close()


def test_a_queue_past_fd_setsize_is_served_and_a_step_waits_in_microseconds() -> None:
    """Hundreds of robots mean a queue socket per robot, past select's FD_SETSIZE (1,024:
    glibc aborts the process); the scheduler's queues sit in one epoll, and ready_now polls.
    The wait for a held packet stays select's (µs), beside the epoll's descriptor."""
    import os
    import resource
    import time

    from channel.shaper.netlink import ready_now

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < 1600:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(1600, hard), hard))
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    tx, rx = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    high = os.dup2(rx.fileno(), 1500)
    try:
        served = []

        class Queue:
            def run(self, block: bool) -> None:
                served.append(os.read(high, 100))

        sched = Scheduler(theirs, DelayLine(np.random.default_rng(1)))
        sched.queues[3] = Queue()
        sched._watch(high, 3)
        assert ready_now([high]) == []
        tx.send(b"frame")
        assert ready_now([high]) == [high]
        assert sched._step() and served == [b"frame"]
        sched.line.add_slot(3)
        packet = _Packet(B)
        sched.held.push(time.monotonic() + 0.0003, 3, packet)  # due in 0.3 ms
        assert sched._step() and packet.verdict == "accept", "the step waits until it is due"
    finally:
        os.close(high)
        for s in (ours, theirs, tx, rx):
            s.close()
