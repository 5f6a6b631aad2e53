"""The O(n²) interference formulation against a plain O(n³) loop that follows QOMET's code."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from channel.model import WlanModel
from channel.pairs import channel_attenuation_db
from channel.radio import (
    ADAPTERS,
    FREQUENCY_A,
    FREQUENCY_BG,
    Compat,
    Environment,
    Radio,
    Standard,
    free_space_loss_db,
)

B_ADAPTERS = sorted(ADAPTERS)


def _pr(radios: list[Radio], pos: np.ndarray, env: Environment) -> np.ndarray:
    n = len(radios)
    pr = np.empty((n, n))
    for t in range(n):
        for r in range(n):
            d = max(float(np.hypot(*(pos[r] - pos[t]))), 0.1)
            f = FREQUENCY_A if radios[t].standard is Standard.A else FREQUENCY_BG
            pr[t, r] = (radios[t].pt_dbm - free_space_loss_db(f) + radios[t].antenna_gain_dbi
                        + radios[r].antenna_gain_dbi - 10 * env.alpha * math.log10(d))
    return pr


def _naive(radios: list[Radio], pos: np.ndarray, env: Environment, compat: Compat):
    """SNR and concurrent-station count per pair, one interferer at a time."""
    n = len(radios)
    pr = _pr(radios, pos, env)
    snr = np.full((n, n), np.nan)
    concurrent = np.zeros((n, n), dtype=int)
    band = [r.standard is Standard.A for r in radios]
    for t in range(n):
        for r in range(n):
            if t == r or band[t] != band[r] or radios[t].channel != radios[r].channel:
                continue
            same = radios[t].standard is radios[r].standard
            std = radios[t].standard if same else Standard.B  # b and g meet at b rates
            side = radios[t] if compat is Compat.QOMET_2_1 else radios[r]
            theta = float(np.float32(ADAPTERS[side.adapter][std][0]))
            noise = 10 ** (env.noise_dbm / 10)
            for j in range(n):
                if j in (t, r) or band[j] != band[r]:
                    continue
                att = channel_attenuation_db(np.array(radios[j].channel - radios[r].channel),
                                             np.array(radios[j].standard is not Standard.B))
                p = pr[j, r] + float(att)
                if p < theta:
                    noise += 10 ** (p / 10)
                else:
                    concurrent[t, r] += 1
            snr[t, r] = pr[t, r] - max(10 * math.log10(noise), -100.0)
    return snr, concurrent


radios_st = st.builds(
    Radio,
    pt_dbm=st.floats(0.0, 20.0),
    adapter=st.just("cisco_abg"),
    standard=st.sampled_from([Standard.B, Standard.G, Standard.A]),
    channel=st.sampled_from([1, 2, 3, 6, 11]),
)
b_radios_st = st.builds(
    Radio,
    pt_dbm=st.floats(0.0, 20.0),
    adapter=st.sampled_from(B_ADAPTERS),
    channel=st.sampled_from([1, 1, 4, 9]),
)


@settings(max_examples=60, deadline=None)
@given(
    radios=st.one_of(st.lists(radios_st, min_size=3, max_size=7),
                     st.lists(b_radios_st, min_size=3, max_size=7)),
    xy=st.lists(st.tuples(st.floats(0, 120), st.floats(0, 120)), min_size=7, max_size=7),
    alpha=st.floats(2.0, 4.0),
    noise=st.floats(-110.0, -80.0),
    compat=st.sampled_from(list(Compat)),
)
def test_vectorised_interference_equals_the_naive_loop(radios, xy, alpha, noise, compat) -> None:
    pos = np.array(xy[: len(radios)])
    env = Environment(alpha=alpha, noise_dbm=noise)
    q = WlanModel(radios, env, compat=compat).step(pos)
    snr, concurrent = _naive(radios, pos, env, compat)
    talk = ~np.isnan(snr)
    assert np.allclose(q.snr[talk], snr[talk], rtol=0, atol=1e-7)
    assert np.array_equal(q.concurrent[talk], concurrent[talk])


def test_concurrent_stations_scale_delay_and_jitter_like_gupta() -> None:
    radios = [Radio()] * 4
    pos = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0], [5.0, 5.0]])
    quiet = WlanModel(radios, Environment(alpha=3.0), interference=False)
    busy = WlanModel(radios, Environment(alpha=3.0), interference=True)
    a, b = quiet.step(pos), busy.step(pos)
    assert b.concurrent[0, 1] == 2  # nodes 2 and 3 are heard above the 1 Mb/s threshold
    scale = math.sqrt(3 * math.log2(3))
    assert math.isclose(b.jitter_ms[0, 1], a.jitter_ms[0, 1] * scale, rel_tol=1e-12)
    assert math.isclose(b.bandwidth_bps[0, 1], a.bandwidth_bps[0, 1] / scale, rel_tol=1e-12)


def test_weak_interferers_raise_the_noise_floor() -> None:
    radios = [Radio()] * 3
    env = Environment(alpha=3.0)
    far = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 300.0]])  # node 2 is heard at −94.5 dBm
    alone = WlanModel(radios[:2], env).step(far[:2])
    q = WlanModel(radios, env).step(far)
    assert q.concurrent[0, 1] == 0
    assert q.snr[0, 1] < alone.snr[0, 1] - 1.0
    assert WlanModel(radios, env, interference=False).step(far).snr[0, 1] == alone.snr[0, 1]
