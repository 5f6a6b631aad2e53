"""WlanModel.step_in_reach against WlanModel.step: any radios, compatibility mode and motion."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from channel import connected
from channel.model import WlanModel
from channel.radio import MAX_ERROR_RATE, Compat, Environment, Radio, Standard

radios_st = st.builds(
    Radio,
    pt_dbm=st.floats(0.0, 20.0),
    adapter=st.just("cisco_abg"),
    standard=st.sampled_from([Standard.B, Standard.G, Standard.A]),
    channel=st.sampled_from([1, 1, 1, 2, 6]),
)
FIELDS = ("pr", "snr", "fer", "num_retr", "op_rate", "loss", "delay_ms", "jitter_ms",
          "bandwidth_bps", "loss_lowest_rate", "concurrent")


@settings(max_examples=60, deadline=None)
@given(
    radios=st.lists(radios_st, min_size=2, max_size=9),
    seed=st.integers(0, 2**16),
    alpha=st.floats(2.0, 4.0),
    sigma=st.sampled_from([0.0, 2.0, 6.0]),
    compat=st.sampled_from(list(Compat)),
    packet=st.sampled_from([100, 1024, 1500]),
    interference=st.booleans(),
)
def test_the_pairs_in_reach_get_the_full_computations_values(
        radios, seed, alpha, sigma, compat, packet, interference) -> None:
    env = Environment(alpha=alpha, sigma_db=sigma)
    full = WlanModel(radios, env, packet, compat, interference)
    reach = WlanModel(radios, env, packet, compat, interference)
    rng = np.random.default_rng(seed)
    r_full, r_reach = np.random.default_rng(seed + 1), np.random.default_rng(seed + 1)
    n = len(radios)
    pos = rng.uniform(0.0, 400.0, (n, 2))
    valid = full._p.valid.reshape(n, n)
    for _ in range(6):
        vel = rng.normal(0.0, 20.0, (n, 2))  # fast, so pairs come into reach and leave it
        pos = pos + vel * 0.25
        q = full.step(pos, vel, r_full)
        s = reach.step_in_reach(pos, vel, r_reach)
        linked = np.zeros(n * n, dtype=bool)
        linked[s.pairs] = connected(s)
        assert np.array_equal(linked, connected(q).ravel())
        assert valid.ravel()[s.pairs].all()
        for name in FIELDS:  # every pair in reach, connected or not, bit for bit
            assert np.array_equal(getattr(q, name).ravel()[s.pairs], getattr(s, name)), name
        out = np.setdiff1d(np.flatnonzero(valid), s.pairs)
        assert (q.fer.ravel()[out] == MAX_ERROR_RATE).all()  # out of reach: capped
        assert np.array_equal(full.rates[valid], reach.rates[valid])
