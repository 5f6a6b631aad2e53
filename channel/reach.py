"""Which ordered pairs are in reach at a step: the one place that decides what the model computes.

A pair is *out of reach* when its FER is at the cap (``MAX_ERROR_RATE``) at every rate of its
ARF ladder. Then everything QOMET derives from it is known without computing it: it is not
:func:`channel.model.connected` (its loss at the lowest rate is the cap's, far above 1 %), the
shaper cuts it, and ARF takes it to its lowest rate (rate index 0) at this step. So the model
computes FER, ARF, the MAC ΔQ and the lowest-rate loss only for the pairs in reach
(:meth:`channel.model.WlanModel.step_in_reach`), and the result is the full computation's for
every pair that can be connected, bit for bit.

How the bound is made, with no probabilistic tail:

* **Statically** (:func:`cap_snr`, once per model): per pair, the SNR at or below which the FER
  is at the cap at every rate. With F_ref = exp(ln c + Th − SNR + 100) (docs/qomet-model.md §3)
  the packet-size rule caps F once F_ref ≥ 1 (``default``, ``qomet-2.1`` with exponent ≥ 1) or
  F_ref·m ≥ 1 (``qomet-1.3``), so the bound is min over the ladder of (ln c + Th + 100 − κ),
  κ = max(0, −ln m). The Doppler term only lowers the SNR of OFDM rates, so it cannot bring a
  pair back. ``qomet-2.1`` with exponent 0 (packets under ~1 kB) never caps: every pair is in
  reach, as QOMET v2.1 has it (connected at any distance).
* **Per step** (:func:`pairs_in_reach`): the SNR of pair (t, r) is Pr(t, r) − N_eff(t, r),
  and N_eff(t, r) ≥ N_floor(r), a floor per receiver (the noise plus the interference at r
  without its loudest below-threshold interferer, never under −100 dBm). Pr is the step's own
  value, shadowing draw included, so there is no "kσ tail" to guess: the test is exact. Pairs
  with Pr(t, r) − N_floor(r) ≤ cap_snr(t, r) − :data:`REACH_MARGIN_DB` are out of reach.

What stays over all pairs is what QOMET itself defines over all pairs: the shadowing draw (one
N(0, σ) per ordered pair a step, the run's stream, so that a logged run replays), the received
power, and the interference sums at each receiver (every station is an interferer there, §7).
Those are a few vectorised passes; the per-pair ARF/MAC pipeline (most of a step) is not.
"""

from __future__ import annotations

import numpy as np

from channel.radio import Compat

#: Safety margin (dB) on the reach test, far above the rounding of the SNR's few operations.
REACH_MARGIN_DB = 1e-6


def cap_snr(
    pair_off: np.ndarray,
    top: np.ndarray,
    fer_table: np.ndarray,
    size_table: np.ndarray,
    compat: Compat,
) -> np.ndarray:
    """Per pair: the SNR (dB) at or below which its FER is at the cap at every ladder rate.

    ``fer_table``/``size_table`` are the model's flat per-rate tables (``channel.pairs``),
    entry ``pair_off + k`` for the pair's rate index k ≤ ``top``; −inf where no SNR caps it.
    """
    m = size_table
    if compat is Compat.QOMET_1_3:  # F = F_ref·m: capped once F_ref ≥ 1/m
        with np.errstate(divide="ignore"):
            kappa = np.maximum(0.0, -np.log(m))
    elif compat is Compat.QOMET_2_1:  # F = 1 − (1 − F_ref)^m, integer m: m = 0 never caps
        kappa = np.where(m >= 1, 0.0, np.inf)
    else:  # F = 1 − (1 − F_ref)^m, real m > 0: capped once F_ref ≥ 1
        kappa = np.zeros_like(m)
    with np.errstate(invalid="ignore"):
        per_entry = np.where(np.isfinite(fer_table), fer_table - kappa, -np.inf)
    key = pair_off * 16 + top  # a ladder is at most 12 rates long
    keys, inverse = np.unique(key, return_inverse=True)
    bound = np.array([per_entry[k // 16 : k // 16 + k % 16 + 1].min() for k in keys.tolist()])
    return bound[inverse.ravel()]


def receiver_floor(noise_mw: float, below_sum: np.ndarray, loudest_below: np.ndarray,
                   floor_dbm: float) -> np.ndarray:
    """Per receiver: a lower bound (dBm) on N_eff over every transmitter (one threshold group).

    N_eff(t, r) = max(10·log10(noise + Σ_{j≠t} below(j, r)), floor): leaving out the loudest
    below-threshold term instead of t's own can only make it smaller. Every operation is
    monotone, so the bound also holds for the rounded values the model computes.
    """
    rest = np.maximum(below_sum - loudest_below, 0.0)
    return np.maximum(10.0 * np.log10(noise_mw + rest), floor_dbm)


def pairs_in_reach(
    pr: np.ndarray, floor: np.ndarray, cap: np.ndarray | float, valid: np.ndarray
) -> np.ndarray:
    """Flat indices (ascending, sender·n + receiver) of the pairs that may be in reach.

    ``pr``: the step's received power of every pair (n², dBm); ``floor``: N_floor per receiver
    (n,); ``cap``: :func:`cap_snr` (n², or one value for all); ``valid``: the pairs that can
    talk at all (n², bool).
    """
    n = floor.shape[0]
    best_snr = pr.reshape(n, n) - floor[None, :]
    near = np.greater(best_snr.ravel(), np.asarray(cap) - REACH_MARGIN_DB)
    near &= valid
    return np.flatnonzero(near)
