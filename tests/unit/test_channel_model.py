"""Behaviour of the vectorised ΔQ model: monotonicity, symmetry, ARF hysteresis, check values."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from channel.deltaq import NO_LINK
from channel.model import WlanModel, connected
from channel.radio import (
    RATES,
    Compat,
    Environment,
    Profile,
    Radio,
    Standard,
    build_rate_tables,
    frame_exchange_us,
)

standards = st.sampled_from(list(Standard))
compats = st.sampled_from(list(Compat))


def _line(distances: list[float]) -> np.ndarray:
    """Node 0 at the origin, one node per distance along x."""
    return np.array([[0.0, 0.0]] + [[d, 0.0] for d in distances])


@settings(max_examples=40, deadline=None)
@given(
    standard=standards,
    compat=compats,
    alpha=st.floats(2.0, 6.0),
    pt=st.floats(0.0, 25.0),
    packet_size=st.integers(64, 2500),
    rate_pick=st.floats(0.0, 1.0),
    distances=st.lists(st.floats(0.1, 400.0), min_size=2, max_size=12),
)
def test_loss_and_delay_never_decrease_with_distance_at_fixed_rate(
    standard, compat, alpha, pt, packet_size, rate_pick, distances
) -> None:
    distances = sorted(distances)
    n = len(distances) + 1
    model = WlanModel([Radio(pt_dbm=pt, standard=standard)] * n, Environment(alpha=alpha),
                      packet_size, compat, interference=False)
    k = round(rate_pick * (len(RATES[standard]) - 1))
    model.rates = np.full((n, n), k)
    q = model.step(_line(distances))
    for name in ("fer", "loss", "delay_ms", "num_retr"):
        row = getattr(q, name)[0, 1:]
        assert np.all(np.diff(row) >= -1e-12), f"{name} decreased with distance: {row}"
    assert np.all(np.diff(q.bandwidth_bps[0, 1:]) <= 1e-6)
    assert np.all(q.op_rate[0, 1:] == RATES[standard][k])


@settings(max_examples=30, deadline=None)
@given(
    standard=standards,
    compat=compats,
    xy=st.lists(st.tuples(st.floats(0, 80), st.floats(0, 80)), min_size=2, max_size=9),
)
def test_symmetric_pairs_have_equal_delta_q_without_shadowing(standard, compat, xy) -> None:
    n = len(xy)
    model = WlanModel([Radio(standard=standard)] * n, Environment(alpha=3.0), 1024, compat,
                      interference=(n == 2))
    positions = np.array(xy)
    for _ in range(3):  # also after ARF has moved the rates
        q = model.step(positions)
        for name in ("pr", "loss", "delay_ms", "jitter_ms", "bandwidth_bps", "op_rate"):
            a = getattr(q, name)
            assert np.array_equal(a, a.T), name


def _walk_rates(model: WlanModel, path: np.ndarray) -> list[tuple[float, int]]:
    out = []
    for x in path:
        q = model.step(np.array([[0.0, 0.0], [x, 0.0]]))
        out.append((float(q.distance[0, 1]), int(model.rates[0, 1])))
    return out


@settings(max_examples=20, deadline=None)
@given(standard=standards, alpha=st.floats(2.5, 5.6), pt=st.floats(5.0, 20.0))
def test_rate_adaptation_has_hysteresis(standard, alpha, pt) -> None:
    """Like the v1.3 reference (down 11→5.5 at 14.0 m, up again at 13.6 m), a rate is
    regained only closer in than where it was lost."""
    model = WlanModel([Radio(pt_dbm=pt, standard=standard)] * 2, Environment(alpha=alpha),
                      interference=False)
    top = len(RATES[standard]) - 1
    q = model.step(np.array([[0.0, 0.0], [0.1, 0.0]]))
    assert model.rates[0, 1] == top and q.op_rate[0, 1] == RATES[standard][top]
    far = 10 ** ((pt + 40.2 + 100) / (10 * alpha))  # beyond any sensitivity threshold
    steps = np.geomspace(0.1, far, 200)
    trace = _walk_rates(model, np.concatenate([steps, steps[::-1]]))
    lost: dict[int, float] = {}
    regained: dict[int, float] = {}
    for (_, before), (d, after) in itertools.pairwise(trace):
        for k in range(after + 1, before + 1):  # rates dropped by the decision taken at d
            lost.setdefault(k, d)
        if after == before + 1:
            regained[after] = d
    assert lost, "the walk never lost a rate"
    for k, d_up in regained.items():
        assert d_up < lost[k], f"rate {k} regained at {d_up:.2f} m, lost at {lost[k]:.2f} m"


def test_reference_hysteresis_points() -> None:
    """The v1.3 reference run: 11→5.5 decided at 13.97 m, 5.5→11 decided at 13.62 m."""
    radios = [Radio(internal_delay_ms=1.0), Radio(adapter="orinoco", internal_delay_ms=1.0)]
    model = WlanModel(radios, Environment(alpha=5.6), 1024, Compat.QOMET_1_3)
    xs = [0.25 * i for i in range(61)] + [15.0 - 0.25 * i for i in range(1, 61)]
    rates = []
    for x in xs:
        model.step(np.array([[0.0, 0.0], [x, 10.0]]))
        rates.append(int(model.rates[0, 1]))
    changes = [(round(float(np.hypot(x, 10.0)), 4), a, b)
               for x, a, b in zip(xs[1:], rates, rates[1:], strict=False) if a != b]
    assert (13.9665, 2, 3) not in changes  # sanity: decisions are recorded at the deciding row
    assert changes[0] == (round(float(np.hypot(9.75, 10)), 4), 3, 2)
    assert (round(float(np.hypot(9.25, 10)), 4), 2, 3) in changes


def test_shadowing_is_seeded_and_per_ordered_pair() -> None:
    def run(seed: int) -> np.ndarray:
        model = WlanModel([Radio()] * 4, Environment(alpha=3.0, sigma_db=4.0))
        return model.step(_line([5.0, 10.0, 20.0]), rng=np.random.default_rng(seed)).pr

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a[0, 1] != a[1, 0]  # A→B and B→A draw independently
    with pytest.raises(ValueError, match="Generator"):
        WlanModel([Radio()] * 2, Environment(sigma_db=1.0)).step(_line([5.0]))


def test_check_values_of_the_specification() -> None:
    expected_t = {1e6: 8972, 2e6: 4516, 5.5e6: 1804, 11e6: 1029}
    for rate, t in expected_t.items():
        assert frame_exchange_us(Profile.B, rate, 1024, rts=False) == t
    model = WlanModel([Radio()] * 2, Environment(alpha=2.0), interference=False)
    bandwidth = {0: 882_568, 1: 1_697_472, 2: 3_875_118, 3: 6_117_998}
    for k, bw in bandwidth.items():
        model.rates = np.full((2, 2), k)
        q = model.step(_line([1.0]))
        assert q.fer[0, 1] < 1e-12
        assert q.bandwidth_bps[0, 1] == pytest.approx(bw, abs=1.0)
    model.rates = np.zeros((2, 2), dtype=int)
    q = model.step(_line([1e4]))
    assert q.fer[0, 1] == pytest.approx(0.999999999)
    assert q.delay_ms[0, 1] == pytest.approx(45.68, abs=0.005)
    assert q.bandwidth_bps[0, 1] == pytest.approx(179e3, rel=0.005)
    assert model.step(_line([10.0])).pr[0, 1] == pytest.approx(-40.2127, abs=1e-4)
    pr_indoor = WlanModel([Radio()] * 2, Environment(alpha=5.6)).step(_line([10.0])).pr[0, 1]
    assert pr_indoor == pytest.approx(-76.2127, abs=1e-4)


def test_integer_exponent_quirk_only_in_qomet_2_1() -> None:
    """v2.x's ⌊(ps + 28)/1024⌋ is 0 below 996 B: F = 0 at any distance."""
    far = _line([60.0])
    buggy = WlanModel([Radio()] * 2, Environment(alpha=5.6), 900, Compat.QOMET_2_1)
    intended = WlanModel([Radio()] * 2, Environment(alpha=5.6), 900, Compat.DEFAULT)
    assert buggy.step(far).fer[0, 1] == 0.0
    assert intended.step(far).fer[0, 1] == pytest.approx(0.999999999)
    assert build_rate_tables(900, Compat.QOMET_2_1).size_factor[0, 0] == 0


def test_adapter_side_depends_on_compat_mode() -> None:
    radios = [Radio(adapter="orinoco"), Radio(adapter="dei80211mr")]  # orinoco is less sensitive
    pos = _line([12.0])
    rx = WlanModel(radios, Environment(alpha=5.6), compat=Compat.QOMET_1_3, interference=False)
    tx = WlanModel(radios, Environment(alpha=5.6), compat=Compat.QOMET_2_1, interference=False)
    for m in (rx, tx):
        m.rates = np.full((2, 2), 3)
    q_rx, q_tx = rx.step(pos), tx.step(pos)
    # 0→1: receiver dei80211mr (v1.3) is better than transmitter orinoco (v2.1)
    assert q_rx.fer[0, 1] < q_tx.fer[0, 1]
    assert q_rx.fer[1, 0] > q_tx.fer[1, 0]


def test_doppler_degrades_only_ofdm_and_only_radial_motion() -> None:
    radios = [Radio(standard=Standard.G)] * 2
    pos = _line([15.0])
    radial = np.array([[0.0, 0.0], [200.0, 0.0]])
    tangential = np.array([[0.0, 0.0], [0.0, 200.0]])

    def fer(velocities, k: int) -> float:
        m = WlanModel(radios, Environment(alpha=3.32), interference=False)
        m.rates = np.full((2, 2), k)
        return float(m.step(pos, velocities).fer[0, 1])

    ofdm54, dsss11 = len(RATES[Standard.G]) - 1, 5
    assert fer(radial, ofdm54) > fer(None, ofdm54)
    assert fer(tangential, ofdm54) == fer(None, ofdm54)
    assert fer(radial, dsss11) == fer(None, dsss11)


def test_row_gives_delta_q_and_cuts_unconnected_pairs() -> None:
    model = WlanModel([Radio()] * 3, Environment(alpha=5.6), interference=False)
    q = model.step(_line([5.0, 500.0]))
    row = q.row(0)
    assert set(row) == {1, 2}
    assert row[1].loss == pytest.approx(q.loss[0, 1]) and not row[1].cut
    assert row[1].bandwidth_bps == pytest.approx(q.bandwidth_bps[0, 1])
    assert row[2] == NO_LINK and row[2].cut
    assert connected(q).tolist() == [[False, True, False], [True, False, False],
                                     [False, False, False]]


def test_radios_on_other_channels_or_bands_cannot_talk() -> None:
    radios = [Radio(channel=1), Radio(channel=6), Radio(standard=Standard.A, channel=1), Radio()]
    q = WlanModel(radios, Environment(alpha=3.0)).step(_line([2.0, 3.0, 4.0]))
    assert not connected(q)[0, 1] and not connected(q)[0, 2] and connected(q)[0, 3]
    assert q.bandwidth_bps[0, 1] == 0 and q.loss[0, 2] == 1.0


def test_bad_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="known: cisco_340, cisco_abg, dei80211mr, orinoco"):
        Radio(adapter="prism2")
    with pytest.raises(ValueError, match=r"no 802\.11g mode"):
        Radio(adapter="orinoco", standard=Standard.G)
    model = WlanModel([Radio()] * 3, Environment())
    with pytest.raises(ValueError, match=r"shape \(3, 2\|3\)"):
        model.step(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="ladder"):
        model.rates = np.full((3, 3), 4)


def test_an_11b_station_puts_11g_pairs_in_compatibility_mode() -> None:
    g = Radio(standard=Standard.G)
    pos = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
    pure = WlanModel([g, g, g], Environment(alpha=3.0)).step(pos)
    mixed = WlanModel([g, g, Radio(standard=Standard.B)], Environment(alpha=3.0)).step(pos)
    assert pure.concurrent[0, 1] == mixed.concurrent[0, 1] == 1
    assert pure.op_rate[0, 1] == mixed.op_rate[0, 1] == 54e6
    # long slot, 11b windows and CTS-to-self: the same rate costs more time
    assert mixed.delay_ms[0, 1] > pure.delay_ms[0, 1] * 1.2
    assert mixed.op_rate[0, 2] == 11e6  # a g–b pair runs at b rates


def test_rts_cts_above_threshold_limits_transmissions_to_four() -> None:
    far = _line([14.0])
    small = WlanModel([Radio()] * 2, Environment(alpha=5.6), 2000, interference=False)
    large = WlanModel([Radio()] * 2, Environment(alpha=5.6), 2400, interference=False)
    for m in (small, large):
        m.rates = np.full((2, 2), 3)
    q_small, q_large = small.step(far), large.step(far)
    assert q_small.loss[0, 1] == pytest.approx(q_small.fer[0, 1] ** 7)
    assert q_large.loss[0, 1] == pytest.approx(q_large.fer[0, 1] ** 4)
    assert large.tables.transmissions == 4
    rts_time = (160 + 96) + (112 + 96) + 2 * 10
    assert large.tables.frame_us[0, 3] == frame_exchange_us(Profile.B, 11e6, 2400, rts=False) \
        + rts_time
