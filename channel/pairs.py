"""Static per-pair tables of a :class:`channel.model.WlanModel`, built once from the radios.

Everything that does not change between steps lives here, flattened over the n² ordered pairs
(index = sender·n + receiver): which pairs can talk and at which standard, the position-free
part of Pr, the summed internal delays, the offsets into the flat FER tables, the timing
profile, and the interference geometry-free parts (adjacent-channel attenuation, threshold
groups, Gupta's scale). The per-step path only gathers from these.

Pair rules: 802.11b and g radios talk at b rates when mixed, a only to a, and radios on
different channels do not talk at all (they still interfere, attenuated by A(Δch)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from channel.radio import (
    ADAPTERS,
    FREQUENCY_A,
    FREQUENCY_BG,
    MAX_RATES,
    SPEED_OF_LIGHT,
    STANDARD_NOISE_DBM,
    STANDARD_ORDER,
    SUBCARRIER_SPACING_HZ,
    Compat,
    Environment,
    Profile,
    Radio,
    RateTables,
    Standard,
    free_space_loss_db,
)
from channel.reach import cap_snr

ADAPTER_NAMES = tuple(sorted(ADAPTERS))
_B, _G, _A = (STANDARD_ORDER.index(s) for s in (Standard.B, Standard.G, Standard.A))


@dataclass(frozen=True, eq=False)
class PairTables:
    """The static per-pair arrays (length n², row-major [sender, receiver]) and small tables."""

    n: int
    valid: np.ndarray  # the pair can talk (same band and channel, not the diagonal)
    invalid_idx: np.ndarray
    pair_std: np.ndarray  # index into STANDARD_ORDER
    std_code: np.ndarray  # pair_std·R: + rate index → entry of the (3, R) rate tables
    base_pr: np.ndarray  # Pt + Gt + Gr − FSL(1 m) − W
    internal_ms: np.ndarray  # internal delay of sender + receiver
    doppler_x: np.ndarray  # π·f/(c·Δf_sub): × radial speed → x of the Doppler term
    pair_off: np.ndarray  # + rate index → entry of fer_table / size_table / ofdm_table
    fer_table: np.ndarray  # ln c + Th + 100 per [adapter, standard, rate] (flat)
    size_table: np.ndarray
    ofdm_table: np.ndarray
    uniform_m: float | None  # the packet-size factor when every used rate shares it
    top: np.ndarray  # highest rate index of the pair's ladder
    ladder: int  # longest ladder among the pairs
    lowest_th: np.ndarray  # sensitivity at the lowest rate (interference noise/station split)
    profile: np.ndarray  # Profile, before 11g compatibility mode
    is_g: np.ndarray
    compat_possible: bool  # an 11g pair may meet an 11b station
    single_profile: int | None
    any_ofdm: bool
    att: np.ndarray  # (n, n) A(Δch) of interferer j at receiver r, −inf if another band
    is_b_node: np.ndarray  # (n,)
    groups: np.ndarray  # distinct lowest_th values
    group_pair: np.ndarray
    noise_mw: float
    scale_table: np.ndarray | None  # sqrt(c·log2 c) for c = concurrent + 1 (1 at 0)
    cap_snr: np.ndarray | float  # SNR at or below which the FER is capped at every rate


def channel_attenuation_db(delta: np.ndarray, ofdm: np.ndarray) -> np.ndarray:
    """Adjacent-channel attenuation A(Δch) for DSSS or OFDM interferers (QOMET §7)."""
    d = np.abs(delta).astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        dsss = np.select(
            [d == 0, d <= 4, d <= 8],
            [0.0, 10 * np.log10((22 - 5 * d) / 22), 10 * np.log10((44 - 5 * d) / 44) - 30],
            -50.0,
        )
        ofdm_att = np.select(
            [d == 0, d <= 3, d <= 7],
            [0.0, 10 * np.log10((18 - 5 * d) / 18), 10 * np.log10((40 - 5 * d) / 40) - 28],
            -40.0,
        )
    return np.where(ofdm, ofdm_att, dsss)


def threshold_table() -> np.ndarray:
    """Sensitivity (dBm, C-float rounded as in QOMET) per [adapter, standard, rate]; inf if none."""
    th = np.full((len(ADAPTER_NAMES), len(STANDARD_ORDER), MAX_RATES), np.inf)
    for a, name in enumerate(ADAPTER_NAMES):
        for s, standard in enumerate(STANDARD_ORDER):
            values = ADAPTERS[name].get(standard)
            if values is not None:
                th[a, s, : len(values)] = np.asarray(values, dtype=np.float32)
    return th


def _links(radios: Sequence[Radio], env: Environment) -> dict:
    n = len(radios)
    std = np.array([STANDARD_ORDER.index(r.standard) for r in radios])
    band_a = std == _A
    chan = np.array([r.channel for r in radios])
    gain = np.array([r.antenna_gain_dbi for r in radios], dtype=float)
    pt = np.array([r.pt_dbm for r in radios], dtype=float)
    valid = (band_a[:, None] == band_a[None, :]) & (chan[:, None] == chan[None, :])
    np.fill_diagonal(valid, False)
    fsl = np.where(band_a, free_space_loss_db(FREQUENCY_A), free_space_loss_db(FREQUENCY_BG))
    delay = np.array([r.internal_delay_ms for r in radios], dtype=float)
    per_speed = math.pi * np.where(band_a, FREQUENCY_A, FREQUENCY_BG) / (
        SPEED_OF_LIGHT * SUBCARRIER_SPACING_HZ)
    return {
        "std": std, "band_a": band_a, "chan": chan,
        "valid": valid.ravel(),
        "pair_std": np.where(std[:, None] == std[None, :], std[:, None], _B).ravel(),
        "base_pr": ((pt - fsl + gain)[:, None] + gain[None, :] - env.wall_db).ravel(),
        "internal_ms": np.add.outer(delay, delay).ravel(),
        "doppler_x": np.broadcast_to(per_speed[:, None], (n, n)).ravel(),
    }


def _fer_lookup(radios: Sequence[Radio], compat: Compat, tables: RateTables, links: dict) -> dict:
    n, pair_std, valid = len(radios), links["pair_std"], links["valid"]
    adapter = np.array([ADAPTER_NAMES.index(r.adapter) for r in radios])
    side = adapter[:, None] if compat.adapter_of_transmitter else adapter[None, :]
    th = threshold_table()
    with np.errstate(invalid="ignore"):
        table = th + tables.log_c[None, :, :] - STANDARD_NOISE_DBM  # F_ref = exp(table − SNR)
    pair_off = (np.broadcast_to(side, (n, n)).ravel() * (len(STANDARD_ORDER) * MAX_RATES)
                + pair_std * MAX_RATES)
    used_std = np.unique(pair_std[valid])
    used = tables.size_factor[used_std][tables.rates[used_std] > 0]
    top = tables.top[pair_std]
    return {
        "std_code": pair_std * MAX_RATES,
        "pair_off": pair_off,
        "fer_table": np.where(np.isfinite(table), table, -np.inf).ravel(),
        "size_table": np.broadcast_to(tables.size_factor, th.shape).ravel(),
        "ofdm_table": np.broadcast_to(tables.ofdm, th.shape).ravel(),
        "uniform_m": float(used[0]) if used.size and np.all(used == used[0]) else None,
        "top": top,
        "ladder": int(top.max()) + 1,
        "lowest_th": th.ravel()[pair_off],
    }


def _profiles(links: dict) -> dict:
    pair_std, valid = links["pair_std"], links["valid"]
    is_g = pair_std == _G
    profile = np.select([pair_std == _B, is_g], [int(Profile.B), int(Profile.G)], int(Profile.A))
    possible = {int(p) for p in np.unique(profile[valid])}
    if is_g.any() and (links["std"] == _B).any():
        possible.add(int(Profile.G_COMPAT))
    return {
        "profile": profile,
        "is_g": is_g,
        "compat_possible": int(Profile.G_COMPAT) in possible,
        "single_profile": next(iter(possible)) if len(possible) == 1 else None,
        "any_ofdm": bool((pair_std[valid] != _B).any()),
    }


def _interference(links: dict, lowest_th: np.ndarray, env: Environment, on: bool) -> dict:
    std, band_a, chan, valid = links["std"], links["band_a"], links["chan"], links["valid"]
    att = channel_attenuation_db(chan[:, None] - chan[None, :], (std != _B)[:, None])
    att = np.where(band_a[:, None] == band_a[None, :], att, -np.inf)
    np.fill_diagonal(att, -np.inf)
    groups = np.unique(lowest_th[valid]) if valid.any() else np.zeros(1)
    concurrent_plus_one = np.arange(len(std), dtype=float) + 1.0
    scale = np.sqrt(concurrent_plus_one * np.log2(concurrent_plus_one)) if on else None
    if scale is not None:
        scale[0] = 1.0
    return {
        "att": att,
        "is_b_node": std == _B,
        "groups": groups,
        "group_pair": np.searchsorted(groups, lowest_th).clip(0, len(groups) - 1),
        "noise_mw": 10.0 ** (env.noise_dbm / 10.0),
        "scale_table": scale,
    }


def build_pair_tables(
    radios: Sequence[Radio],
    environment: Environment,
    compat: Compat,
    tables: RateTables,
    interference: bool,
) -> PairTables:
    """All static per-pair arrays of a model over ``radios``."""
    links = _links(radios, environment)
    fer = _fer_lookup(radios, compat, tables, links)
    fields = {**links, **fer, **_profiles(links),
              **_interference(links, fer["lowest_th"], environment, interference)}
    for scratch in ("std", "band_a", "chan"):
        del fields[scratch]
    cap = cap_snr(fer["pair_off"], fer["top"], fer["fer_table"], fer["size_table"], compat)
    for name in _PER_PAIR:
        fields[name] = _uniform(fields[name])
    return PairTables(n=len(radios), invalid_idx=np.flatnonzero(~links["valid"]),
                      cap_snr=float(cap[0]) if np.all(cap == cap[0]) else cap, **fields)


#: The per-pair tables that are one value for every pair when all radios are alike.
_PER_PAIR = ("pair_std", "std_code", "base_pr", "internal_ms", "doppler_x", "pair_off", "top",
             "lowest_th", "profile", "is_g", "group_pair")


def _uniform(values: np.ndarray) -> np.ndarray:
    """``values``, or one value seen n² times (a read-only view, no memory) when all agree:
    ~12 arrays of n² entries are 400 MB at 2,000 robots of one radio."""
    if values.size and np.all(values == values.flat[0]):
        return np.broadcast_to(values.flat[0:1], values.shape)
    return values
