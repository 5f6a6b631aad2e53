"""Radio settings, environments and the per-rate tables of QOMET's 802.11 model.

Everything here is plain, frozen data plus the tables computed once from it (per-rate receiver
sensitivity, FER constants, frame-exchange durations and back-off sums), so the per-step model in
:mod:`channel.model` only gathers and multiplies. The numbers are QOMET's (deltaQ ``wlan.c``,
summarised in ``docs/qomet-model.md`` sections 2-6); units are dBm, dB, m and µs.

Compatibility modes reproduce the behaviour of a given QOMET release, quirks included:

* ``default`` — the model as intended: the receiver's adapter sets the sensitivity, and the FER
  of a packet of ``ps`` bytes is ``1 − (1 − F_ref)^((ps + hdr)/PSDU)`` with a real exponent.
* ``qomet-1.3`` — receiver's adapter, linear size rule ``F = F_ref·(ps + hdr)/PSDU``
  (which overshoots 1 for large F_ref and is only capped afterwards).
* ``qomet-2.1`` — transmitter's adapter, and the exponent is an integer division
  ``⌊(ps + hdr)/PSDU⌋``: any packet under 996 B (DSSS) / 969 B (OFDM) gets F = 0 at every distance.
  (As coded, v2.1 also raises ``1 − F_ref`` to that power when F_ref > 1, so an even exponent —
  packets of 2020 B and more — turns F back to 0 far away; that artefact is not reproduced:
  F_ref is capped at 1 first.)

All modes keep QOMET's C ``float`` rounding of the FER constants (0.08, 0.10) and thresholds,
without which bandwidths differ from QOMET's in the 8th digit.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

SPEED_OF_LIGHT = 2.9979e8  # m/s, as in QOMET
FREQUENCY_BG = 2.4448e9  # Hz
FREQUENCY_A = 5.2e9  # Hz
STANDARD_NOISE_DBM = -100.0  # N_eff never goes below this (best case the FER model was fitted at)
MAX_ERROR_RATE = 0.999999999
MIN_DISTANCE_M = 0.1
SUBCARRIER_SPACING_HZ = 312.5e3
ARF_DOWN, ARF_UP, ARF_KEEP = 0.5, 0.5, 0.5  # ARF thresholds on F², (1−F)^10 and F(next rate)
MAX_TRANSMISSIONS, MAX_TRANSMISSIONS_RTS = 7, 4
INITIAL_RATE_ITERATIONS = 13


class Standard(enum.Enum):
    """An IEEE 802.11 PHY; the value is how QOMET's scenario files spell it."""

    B = "802.11b"
    G = "802.11g"
    A = "802.11a"

    @classmethod
    def parse(cls, text: str) -> Standard:
        for member in cls:
            if text in (member.value, member.value[-1], member.name):
                return member
        known = ", ".join(m.value for m in cls)
        raise ValueError(f"unknown WLAN standard {text!r}; known: {known}")


class Compat(enum.Enum):
    """Which QOMET release the model imitates (see the module docstring)."""

    DEFAULT = "default"
    QOMET_1_3 = "qomet-1.3"
    QOMET_2_1 = "qomet-2.1"

    @property
    def adapter_of_transmitter(self) -> bool:
        return self is Compat.QOMET_2_1

    @classmethod
    def parse(cls, text: str) -> Compat:
        for member in cls:
            if text == member.value:
                return member
        known = ", ".join(m.value for m in cls)
        raise ValueError(f"unknown compatibility mode {text!r}; known: {known}")


#: Rates (bit/s) of each standard, ascending: the ARF ladder.
RATES: dict[Standard, tuple[float, ...]] = {
    Standard.B: (1e6, 2e6, 5.5e6, 11e6),
    Standard.G: (1e6, 2e6, 5.5e6, 6e6, 9e6, 11e6, 12e6, 18e6, 24e6, 36e6, 48e6, 54e6),
    Standard.A: (6e6, 9e6, 12e6, 18e6, 24e6, 36e6, 48e6, 54e6),
}
#: Data bits per OFDM symbol, by rate.
NDBPS = {6e6: 24, 9e6: 36, 12e6: 48, 18e6: 72, 24e6: 96, 36e6: 144, 48e6: 192, 54e6: 216}

#: Receiver sensitivity thresholds (dBm) per adapter and standard, one per rate of RATES.
ADAPTERS: dict[str, dict[Standard, tuple[float, ...]]] = {
    "orinoco": {Standard.B: (-94, -91, -87, -82)},
    "dei80211mr": {Standard.B: (-98, -95, -91, -88)},
    "cisco_340": {Standard.B: (-90, -88, -87, -83)},
    "cisco_abg": {
        Standard.B: (-94, -93, -92, -90),
        Standard.G: (-94, -93, -92, -91.33, -90.67, -90, -88, -86, -84, -80, -75, -71),
        Standard.A: (-87, -85.75, -84.5, -83.25, -82, -79, -74, -72),
    },
}
DEFAULT_ADAPTER = "cisco_abg"


def check_adapter(name: str, standard: Standard) -> None:
    """Raise a ValueError naming the known adapters if ``name`` cannot run ``standard``."""
    if name not in ADAPTERS:
        raise ValueError(f"unknown adapter {name!r}; known: {', '.join(sorted(ADAPTERS))}")
    if standard not in ADAPTERS[name]:
        able = ", ".join(sorted(a for a, tables in ADAPTERS.items() if standard in tables))
        raise ValueError(f"adapter {name!r} has no {standard.value} mode; use one of: {able}")


def free_space_loss_db(frequency_hz: float) -> float:
    """Free-space loss at d0 = 1 m: 20·log10(4π·f/c) (40.2127 dB at 2.4448 GHz)."""
    return 20.0 * math.log10(4.0 * math.pi * frequency_hz / SPEED_OF_LIGHT)


@dataclass(frozen=True, slots=True)
class Radio:
    """One node's WLAN interface.

    ``channel`` only matters for interference (adjacent-channel attenuation); two radios on
    different channels or in different bands (a vs b/g) cannot talk to each other at all.
    """

    pt_dbm: float = 20.0
    antenna_gain_dbi: float = 0.0
    adapter: str = DEFAULT_ADAPTER
    standard: Standard = Standard.B
    channel: int = 1
    internal_delay_ms: float = 0.0

    def __post_init__(self) -> None:
        check_adapter(self.adapter, self.standard)


@dataclass(frozen=True, slots=True)
class Environment:
    """Propagation environment: path-loss exponent α, shadowing σ (dB), wall loss W (dB), noise."""

    alpha: float = 2.0
    sigma_db: float = 0.0
    wall_db: float = 0.0
    noise_dbm: float = -100.0

    def __post_init__(self) -> None:
        if self.alpha <= 0 or self.sigma_db < 0:
            raise ValueError(f"environment needs alpha > 0 and sigma >= 0, got {self}")


@dataclass(frozen=True, slots=True)
class Preset:
    """A named environment together with the radio setting that gives the thesis' range."""

    name: str
    environment: Environment
    radio: Radio = field(default_factory=Radio)
    packet_size: int = 1024
    note: str = ""


def _as_float32(value: float) -> float:
    """QOMET keeps the FER constants and thresholds in C ``float``: round like it does."""
    return float(np.float32(value))


def _is_ofdm(standard: Standard, rate: float) -> bool:
    return standard is Standard.A or (standard is Standard.G and rate in NDBPS)


@dataclass(frozen=True, slots=True)
class Mac:
    """802.11 MAC timing of one profile (µs): SIFS, slot and the contention windows."""

    sifs: int
    slot: int
    cw: tuple[int, ...]

    @property
    def difs(self) -> int:
        return self.sifs + 2 * self.slot


CW_B = (31, 63, 127, 255, 511, 1023, 1023)
CW_AG = (15, 31, 63, 127, 255, 511, 1023)


class Profile(enum.IntEnum):
    """Timing profile of a pair: its standard, with 11g split by ERP compatibility mode."""

    B = 0
    G = 1
    G_COMPAT = 2  # an 11b station is within carrier sense: long slot, b windows, CTS-to-self
    A = 3

    @property
    def standard(self) -> Standard:
        return {0: Standard.B, 1: Standard.G, 2: Standard.G, 3: Standard.A}[int(self)]

    @property
    def mac(self) -> Mac:
        return {
            Profile.B: Mac(10, 20, CW_B),
            Profile.G: Mac(10, 9, CW_AG),
            Profile.G_COMPAT: Mac(10, 20, CW_B),
            Profile.A: Mac(16, 9, CW_AG),
        }[self]


def frame_exchange_us(profile: Profile, rate: float, packet_size: int, rts: bool) -> float:
    """Duration of one DATA + ACK exchange (with RTS/CTS or CTS-to-self when they apply)."""
    mac, standard = profile.mac, profile.standard
    if _is_ofdm(standard, rate):
        phy, ext = 20, (6 if standard is Standard.G else 0)
        data_sym = math.ceil((22 + 224 + 8 * packet_size) / NDBPS[rate])
        ack_sym = math.ceil((22 + 112) / NDBPS[rate])
        t = mac.difs + phy + 4 * data_sym + ext + mac.sifs + phy + 4 * ack_sym + ext
    else:
        phy = 192 if rate == 1e6 else 96  # short preamble except at 1 Mb/s
        t = (mac.difs + phy + math.ceil((224 + 8 * packet_size) * 1e6 / rate) + mac.sifs + phy
             + math.ceil(112 * 1e6 / rate))  # QOMET sends the ACK at the data rate
    basic = 6e6 if standard is Standard.A else 1e6
    if rts:
        t += (160 + phy) * 1e6 / basic + (112 + phy) * 1e6 / basic + 2 * mac.sifs
    elif profile is Profile.G_COMPAT:
        t += (112 + phy) * 1e6 / basic + mac.sifs
    return float(t)


@dataclass(frozen=True)
class RateTables:
    """Per (profile, rate index) constants, padded to the longest ladder (12 rates).

    The mean time until the (i+1)-th transmission of a packet ends is
    ``D[i] = (i + 1)·frame_us[p, k] + backoff_us[p, i]``; the FER constants are indexed
    [standard, k] with the standards in STANDARD_ORDER (B, G, A).
    """

    packet_size: int
    transmissions: int
    rates: np.ndarray  # (3, R) bit/s, 0 where the ladder is shorter
    top: np.ndarray  # (3,) index of the highest rate
    log_c: np.ndarray  # (3, R) ln(0.08) DSSS / ln(0.10) OFDM
    ofdm: np.ndarray  # (3, R) bool
    size_factor: np.ndarray  # (3, R) (ps + hdr)/PSDU (exponent or linear factor, per compat)
    frame_us: np.ndarray  # (4, R) one DATA+ACK exchange per profile and rate
    backoff_us: np.ndarray  # (4, T) Σ_{j≤i} CW[j]·slot/2 per profile
    jitter_extra: np.ndarray  # (4,) ⌊slot·(CW0 + 1)/4⌋ added to J[0]

    def delays(self, profile: int, rate_index: int) -> np.ndarray:
        """D[0..T-1] (µs) of one profile and rate: QOMET's per-attempt cumulative delays."""
        i = np.arange(self.transmissions)
        return (i + 1) * self.frame_us[profile, rate_index] + self.backoff_us[profile]


STANDARD_ORDER = (Standard.B, Standard.G, Standard.A)
MAX_RATES = max(len(r) for r in RATES.values())


def build_rate_tables(packet_size: int, compat: Compat, rts_threshold: int = 2347) -> RateTables:
    """Compute every per-rate constant once for a packet size and compatibility mode."""
    if packet_size <= 0:
        raise ValueError(f"packet_size must be positive, got {packet_size}")
    rts = packet_size > rts_threshold
    n_tx = MAX_TRANSMISSIONS_RTS if rts else MAX_TRANSMISSIONS
    shape = (len(STANDARD_ORDER), MAX_RATES)
    rates, log_c, size = np.zeros(shape), np.full(shape, -np.inf), np.zeros(shape)
    ofdm = np.zeros(shape, dtype=bool)
    for s, std in enumerate(STANDARD_ORDER):
        for k, rate in enumerate(RATES[std]):
            rates[s, k], ofdm[s, k] = rate, _is_ofdm(std, rate)
            log_c[s, k] = math.log(_as_float32(0.10 if ofdm[s, k] else 0.08))
            hdr, psdu = (31, 1000) if ofdm[s, k] else (28, 1024)
            if compat is Compat.QOMET_2_1:
                size[s, k] = (packet_size + hdr) // psdu
            else:
                size[s, k] = (packet_size + hdr) / psdu
    frame = np.zeros((len(Profile), MAX_RATES))
    backoff = np.zeros((len(Profile), n_tx))
    extra = np.zeros(len(Profile))
    for p in Profile:
        mac = p.mac
        extra[p] = (mac.slot * (mac.cw[0] + 1)) // 4
        backoff[p] = np.cumsum([cw * mac.slot / 2.0 for cw in mac.cw[:n_tx]])
        for k, rate in enumerate(RATES[p.standard]):
            frame[p, k] = frame_exchange_us(p, rate, packet_size, rts)
    top = np.array([len(RATES[s]) - 1 for s in STANDARD_ORDER])
    return RateTables(packet_size, n_tx, rates, top, log_c, ofdm, size, frame, backoff, extra)
