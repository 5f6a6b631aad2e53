"""The numpy hot path agrees with the scalar spec and builders, byte for byte."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from channel.deltaq import DeltaQ
from channel.shaper import batch
from channel.shaper import netlink as nl
from channel.shaper.spec import Peer, htb_burst_bytes, htb_quantum, netem_limit, quantise
from channel.shaper.wire import ENTRY


def numbered(message: bytes, seq: int) -> bytes:
    return message[:8] + struct.pack("=I", seq) + message[12:]


def random_quality(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    loss = rng.choice([0.0, 0.05, 0.5, 0.9999, 1.0]) * rng.random(n) + (rng.random(n) < 0.1)
    delay = rng.uniform(0, 80, n) * (rng.random(n) > 0.1)
    jitter = rng.uniform(0, 10, n)
    bw = rng.uniform(-1e6, 6e7, n)
    return loss, delay, jitter, bw


@pytest.mark.parametrize("seed", range(5))
def test_quantise_arrays_matches_the_scalar_quantise(seed: int) -> None:
    rng = np.random.default_rng(seed)
    loss, delay, jitter, bw = random_quality(rng, 2000)
    rows = batch.quantise_arrays(loss, delay, jitter, bw)
    for i in range(len(loss)):
        want = quantise(DeltaQ(float(loss[i]), float(delay[i]), float(jitter[i]), float(bw[i])))
        assert batch.from_row(rows[i]) == want, i


def test_unlinked_pairs_are_cut_whatever_their_values() -> None:
    nan = np.array([np.nan, 0.1])
    rows = batch.quantise_arrays(
        nan, nan, nan, np.array([0.0, 1e6]), linked=np.array([False, True])
    )
    assert rows[0].tolist() == batch.CUT_ROW.tolist()
    assert rows[1, 0] == 0
    with pytest.raises(ValueError, match="delay_ms"):
        batch.quantise_arrays(nan, nan, nan, np.array([1e6, 1e6]))


def test_htb_batch_equals_scalar_messages() -> None:
    classids = np.array([0x10001, 0x10002, 0x1006D])
    rates = np.array([8_000, 2_000_000, 54_000_000])
    packed = batch.htb_class_batch(7, classids, rates, first_seq=40)
    want = b"".join(
        numbered(nl.htb_class(7, int(c), int(r), htb_burst_bytes(int(r)), htb_quantum(int(r)),
                              create=False, ack=False), 40 + i)
        for i, (c, r) in enumerate(zip(classids, rates, strict=True))
    )  # fmt: skip
    assert packed == want


def test_netem_batch_equals_scalar_messages() -> None:
    rows = batch.quantise_arrays(
        np.array([0.1, 0.0, 1.0]),
        np.array([20.0, 0.0, 5.0]),
        np.array([1.5, 0.0, 0.0]),
        np.array([2e6, 54e6, 1e6]),
    )
    minors = np.array([1, 2, 3])
    peers = [Peer(f"p{m}", f"10.0.0.{m}", int(m)) for m in minors]
    handles = np.array([p.netem_handle for p in peers])
    classids = np.array([p.classid for p in peers])
    packed = batch.netem_batch(9, handles, classids, rows, first_seq=5)
    want = b""
    for i, row in enumerate(rows):
        q = batch.from_row(row)
        message = nl.netem_qdisc(
            9, (0x1000 + int(minors[i])) << 16, 0x10000 | int(minors[i]),
            delay_us=q.delay_us, jitter_us=q.jitter_us, loss_u32=nl.loss_to_u32(q.loss_probability),
            limit=netem_limit(q), create=False, ack=False,
        )  # fmt: skip
        want += numbered(message, 5 + i)
    assert packed == want


def test_update_entries_use_the_wire_layout() -> None:
    rows = batch.quantise_arrays(
        np.array([0.1, 1.0]), np.array([20.0, 0]), np.zeros(2), np.full(2, 1e6)
    )
    ips = np.array([bytes([10, 0, 0, 2]), bytes([10, 0, 0, 3])], dtype="S4")
    assert batch.update_entries(ips, rows) == ENTRY.pack(
        bytes([10, 0, 0, 2]), 100_000, 20_000, 0
    ) + ENTRY.pack(bytes([10, 0, 0, 3]), 1_000_000, 0, 0)


def test_step_message_reaches_each_senders_table() -> None:
    from channel.shaper.scheduler import DelayLine
    from channel.shaper.wire import MANY_HEAD, decode_many

    rows = batch.quantise_arrays(
        np.array([0.1, 0.0, 1.0]), np.array([20.0, 5.0, 0.0]), np.zeros(3), np.full(3, 1e6)
    )
    ips = np.array([bytes([10, 0, 0, 2]), bytes([10, 0, 0, 3]), bytes([10, 0, 0, 2])], dtype="S4")
    slots = np.array([0, 0, 1])
    message = MANY_HEAD.pack(b"M", 3) + batch.many_entries(slots, ips, rows)
    line = DelayLine(np.random.default_rng(0))
    line.add_slot(0)
    line.add_slot(1)
    line.update_many(decode_many(message))
    assert line.pairs[0][bytes([10, 0, 0, 3])].delay_s == pytest.approx(0.005)
    assert line.pairs[0][bytes([10, 0, 0, 2])].loss_ppm == 100_000
    assert line.pairs[1][bytes([10, 0, 0, 2])].loss_ppm == 1_000_000  # same ip, other sender
    with pytest.raises(ValueError, match="3 entries"):
        decode_many(message[:-2])
