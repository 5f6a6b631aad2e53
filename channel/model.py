"""The QOMET WLAN ΔQ model, vectorised over every ordered pair of nodes.

One :class:`WlanModel` holds a scenario's radios, its environment and the per-pair ARF rate
state; each :meth:`WlanModel.step` turns node positions (and velocities, for the OFDM Doppler
term) into a :class:`PairQuality`: n×n arrays of Pr, SNR, FER, retransmissions, operating rate,
loss rate, delay, jitter and bandwidth, row = sender, column = receiver. The step is pure apart
from the rate state it carries over (as QOMET does) and the shadowing drawn from the caller's
``numpy.random.Generator``; there is no I/O and no Python loop over pairs.

:meth:`WlanModel.step_in_reach` is the same pipeline, the same draws, with FER, ARF, the MAC
ΔQ and the lowest-rate loss computed only for the pairs in reach (:mod:`channel.reach`, which
alone decides them; the rest are capped at every rate, so not connected): a
:class:`ReachQuality`, what the master uses. Received power, the shadowing draw and the
interference sums stay over every pair (QOMET defines them so; ``docs/qomet-model.md`` §11).

How the pieces map onto ``docs/qomet-model.md``:

* §1-2 received power, noise and SNR: one n×n expression; shadowing N(0, σ) per ordered pair.
* §3 FER at any rate: ``exp(ln c_k + Th_k − SNR − 100)`` through the packet-size rule of the
  compatibility mode (:class:`channel.radio.Compat`). Thresholds and constants are small tables
  gathered by integer codes, so a per-pair FER at per-pair rates is a handful of array ops.
* §3 Doppler (OFDM rates only): from the radial relative speed of the pair (the rate at which
  their distance changes), which is what shifts the carrier; motion across the line of sight
  does not.
* §5 ARF: F at the current rate for all pairs; F one rate up only for the pairs that may go up;
  "step down until F² < 0.5" evaluates every lower rate at once, only for the (few) pairs
  that go down.
* §6 delay/jitter: the per-rate sums D[i] are precomputed (:func:`channel.radio.build_rate_tables`);
  a step evaluates the two weighted means as polynomials in F.
* §7 interference, O(n²): per receiver r and per sensitivity threshold θ (few distinct values),
  the total power of every node below θ (noise) and the count of nodes above θ (concurrent
  stations); a pair (t, r) then subtracts its own transmitter's term. Each interferer's power is
  its Pr at r (same shadowing draw) plus the adjacent-channel attenuation A(Δch). The wanted
  transmitter never interferes with itself (QOMET v2 could count it through its other links).

Static per-pair arrays (who can talk, the position-free part of Pr, table offsets, the
interference attenuation) are built once by :mod:`channel.pairs`. "Connected" is defined once,
in :func:`connected`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from channel.deltaq import NO_LINK, DeltaQ
from channel.pairs import PairTables, build_pair_tables
from channel.radio import (
    ARF_DOWN,
    ARF_KEEP,
    ARF_UP,
    INITIAL_RATE_ITERATIONS,
    MAX_ERROR_RATE,
    MAX_RATES,
    MIN_DISTANCE_M,
    STANDARD_NOISE_DBM,
    Compat,
    Environment,
    Profile,
    Radio,
    build_rate_tables,
)
from channel.reach import pairs_in_reach, receiver_floor

#: A pair is connected while its loss rate at the lowest rate of its standard stays below this.
CONNECTED_MAX_LOSS = 0.01

_DOPPLER_K = 10.0 / (3.0 * math.log(10.0))
_DOWN_FER = math.sqrt(ARF_DOWN)
_UP_FER = min(1.0 - ARF_UP ** 0.1, _DOWN_FER)


@dataclass(frozen=True)
class PairQuality:
    """ΔQ and the radio quantities behind it for every ordered pair of one step.

    All arrays are n×n, indexed [sender, receiver]; the diagonal and pairs that cannot talk
    (different band or channel) hold a cut link (loss 1, bandwidth 0, Pr −inf).
    ``loss_lowest_rate`` is the loss rate the pair would have at its standard's lowest rate:
    what :func:`connected` looks at.
    """

    distance: np.ndarray
    pr: np.ndarray
    snr: np.ndarray
    fer: np.ndarray
    num_retr: np.ndarray
    op_rate: np.ndarray
    loss: np.ndarray
    delay_ms: np.ndarray
    jitter_ms: np.ndarray
    bandwidth_bps: np.ndarray
    loss_lowest_rate: np.ndarray
    concurrent: np.ndarray

    @property
    def n(self) -> int:
        return int(self.loss.shape[0])

    def delta_q(self, sender: int, receiver: int) -> DeltaQ:
        """The ΔQ record of one ordered pair; :data:`NO_LINK` when it is not :func:`connected`."""
        if not self.loss_lowest_rate[sender, receiver] < CONNECTED_MAX_LOSS:
            return NO_LINK
        return DeltaQ(
            loss=float(self.loss[sender, receiver]),
            delay_ms=float(self.delay_ms[sender, receiver]),
            jitter_ms=float(self.jitter_ms[sender, receiver]),
            bandwidth_bps=float(self.bandwidth_bps[sender, receiver]),
        )

    def row(self, sender: int) -> dict[int, DeltaQ]:
        """ΔQ from ``sender`` to every other node (what one sender's shaper needs).

        Pairs that are not :func:`connected` come back as :data:`NO_LINK` (``cut`` is True),
        so the shaper's "block or shape" decision is the model's own definition.
        """
        linked = (self.loss_lowest_rate[sender] < CONNECTED_MAX_LOSS).tolist()
        columns = zip(linked, self.loss[sender].tolist(), self.delay_ms[sender].tolist(),
                      self.jitter_ms[sender].tolist(), self.bandwidth_bps[sender].tolist(),
                      strict=True)
        return {
            j: DeltaQ(loss, delay, jitter, bandwidth) if ok else NO_LINK
            for j, (ok, loss, delay, jitter, bandwidth) in enumerate(columns)
            if j != sender
        }


@dataclass(frozen=True)
class ReachQuality:
    """:class:`PairQuality` of the pairs in reach only (:mod:`channel.reach`).

    ``pairs`` are flat pair indices (sender·n + receiver, ascending) with their ``sender`` and
    ``receiver``; every field is one value per pair, as PairQuality's entry for it. Every
    ordered pair not listed is out of reach: not connected (the shaper cuts it).
    """

    n: int
    pairs: np.ndarray
    sender: np.ndarray
    receiver: np.ndarray
    distance: np.ndarray
    pr: np.ndarray
    snr: np.ndarray
    fer: np.ndarray
    num_retr: np.ndarray
    op_rate: np.ndarray
    loss: np.ndarray
    delay_ms: np.ndarray
    jitter_ms: np.ndarray
    bandwidth_bps: np.ndarray
    loss_lowest_rate: np.ndarray
    concurrent: np.ndarray

    def find(self, sender: int, receiver: int) -> int | None:
        """Where the pair sits in the arrays, or None when it is out of reach."""
        flat = sender * self.n + receiver
        k = int(np.searchsorted(self.pairs, flat))
        return k if k < self.pairs.size and self.pairs[k] == flat else None

    def delta_q(self, sender: int, receiver: int) -> DeltaQ:
        """The ΔQ record of one ordered pair; :data:`NO_LINK` when it is not :func:`connected`."""
        k = self.find(sender, receiver)
        if k is None or not self.loss_lowest_rate[k] < CONNECTED_MAX_LOSS:
            return NO_LINK
        return DeltaQ(loss=float(self.loss[k]), delay_ms=float(self.delay_ms[k]),
                      jitter_ms=float(self.jitter_ms[k]),
                      bandwidth_bps=float(self.bandwidth_bps[k]))


@dataclass(frozen=True)
class _PairSet:
    """The static per-pair tables of the pairs one step computes: all (``pairs`` None, the
    tables themselves, no copy) or the pairs in reach (gathered)."""

    pairs: np.ndarray | None
    size: int
    sender: np.ndarray
    receiver: np.ndarray
    pair_off: np.ndarray
    top: np.ndarray
    profile: np.ndarray
    is_g: np.ndarray
    std_code: np.ndarray
    internal_ms: np.ndarray
    doppler_x: np.ndarray
    group: np.ndarray

    @classmethod
    def of(cls, p: PairTables, pairs: np.ndarray | None) -> _PairSet:
        names = ("pair_off", "top", "profile", "is_g", "std_code", "internal_ms", "doppler_x",
                 "group_pair")
        values = [getattr(p, name) for name in names]
        if pairs is None:
            everyone = np.arange(p.n)
            ends = [np.repeat(everyone, p.n), np.tile(everyone, p.n)]
        else:
            ends = [pairs // p.n, pairs % p.n]
            values = [v[pairs] for v in values]
        return cls(pairs, p.n * p.n if pairs is None else pairs.size, *ends, *values)

    def take(self, full: np.ndarray) -> np.ndarray:
        """A per-pair array over all n² pairs, restricted to this set."""
        return full if self.pairs is None else full[self.pairs]


@dataclass(frozen=True)
class _Group:
    """One interference threshold group of a step: flat [interferer, receiver] arrays and the
    per-receiver sums over every interferer."""

    above: np.ndarray  # n² bool: heard above θ (a concurrent station)
    below_mw: np.ndarray  # n²: power (mW) of the interferers below θ (noise), 0 above
    below_sum: np.ndarray  # (n,) Σ over interferers of below_mw at each receiver
    count: np.ndarray  # (n,) interferers above θ at each receiver
    b_count: np.ndarray | None  # (n,) of those, the 11b stations (11g compatibility mode)
    below_dense: np.ndarray  # below_mw as (n, n)


def connected(quality: PairQuality, max_loss: float = CONNECTED_MAX_LOSS) -> np.ndarray:
    """Boolean n×n matrix: True where the sender reaches the receiver.

    The one definition used by the Map Manager (neighbour detection) and the shaper (cut or
    shape): the pair's loss rate at the lowest rate of its standard is below ``max_loss``
    (1 %). Using the lowest rate rather than the current one keeps ARF's one-step hysteresis
    (a link just before it steps down can lose 30-50 % at the old rate) from making
    neighbours flicker; the ΔQ applied to a connected pair is still the current-rate one.
    """
    return quality.loss_lowest_rate < max_loss


def _power(x: np.ndarray, exponent: int) -> np.ndarray:
    """x**exponent by repeated squaring (much cheaper than numpy's generic pow)."""
    result, base = None, x
    while exponent:
        if exponent & 1:
            result = base.copy() if result is None else result * base
        exponent >>= 1
        if exponent:
            base = base * base
    return np.ones_like(x) if result is None else result


def _polynomial(coefficients: list, x: np.ndarray) -> np.ndarray:
    """Σ c_i·x^i by Horner's rule; coefficients low to high, scalars or arrays like x."""
    acc = x * coefficients[-1]
    for c in coefficients[-2:0:-1]:
        acc += c
        acc *= x
    acc += coefficients[0]
    return acc


class WlanModel:
    """QOMET's WLAN model for a fixed set of nodes, carrying per-pair ARF state between steps."""

    def __init__(
        self,
        radios: Sequence[Radio],
        environment: Environment,
        packet_size: int = 1024,
        compat: Compat = Compat.DEFAULT,
        interference: bool = True,
        rts_threshold: int = 2347,
    ) -> None:
        if len(radios) < 1:
            raise ValueError("WlanModel needs at least one radio")
        self.radios = tuple(radios)
        self.environment = environment
        self.packet_size = packet_size
        self.compat = compat
        self.interference = interference
        self.tables = build_rate_tables(packet_size, compat, rts_threshold)
        self.n = len(self.radios)
        self._p = build_pair_tables(self.radios, environment, compat, self.tables, interference)
        codes = np.arange(len(Profile) * MAX_RATES)
        self._capped: tuple[np.ndarray, ...] | None = None
        with np.errstate(divide="ignore", invalid="ignore"):
            self._capped = self._mac(np.full(codes.shape, MAX_ERROR_RATE), codes)
        self._rate: np.ndarray | None = None
        #: the pairs of the last step_in_reach (None: unknown, any pair may have a rate > 0)
        self._reach: np.ndarray | None = None

    # ------------------------------------------------------------------ state
    @property
    def rates(self) -> np.ndarray | None:
        """Current ARF rate index per pair (n×n) or None before the first step. After
        :meth:`step_in_reach`, pairs that cannot talk (the diagonal, other channels) hold 0,
        where :meth:`step` leaves whatever ARF made of them; neither is ever used."""
        return None if self._rate is None else self._rate.reshape(self.n, self.n).copy()

    @rates.setter
    def rates(self, value: np.ndarray | None) -> None:
        """Set the ARF state (n×n rate indices into each pair's ladder), e.g. to restore it."""
        self._reach = None
        if value is None:
            self._rate = None
            return
        rate = np.asarray(value)
        if rate.shape != (self.n, self.n) or not np.issubdtype(rate.dtype, np.integer):
            raise ValueError(f"rates must be an integer array of shape ({self.n}, {self.n})")
        flat = rate.astype(np.int64).ravel()
        if (flat < 0).any() or (flat > self._p.top).any():
            raise ValueError("a rate index is outside its pair's rate ladder")
        self._rate = flat.copy()

    def reset(self) -> None:
        """Forget the rate state: the next step starts every pair as a new connection."""
        self._rate, self._reach = None, None

    # ------------------------------------------------------------------ per step
    def step(
        self,
        positions: np.ndarray,
        velocities: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
    ) -> PairQuality:
        """ΔQ of every ordered pair at these positions (m, shape (n, 2) or (n, 3)).

        ``velocities`` (m/s, same shape) feed the OFDM Doppler term; ``rng`` draws shadowing
        and is required when σ > 0. The rates chosen by ARF at this step apply to the next.
        This is the full computation; :meth:`step_in_reach` gives the same ΔQ for every pair
        that can be connected, at a cost that grows with those pairs.
        """
        arrays, _ = self._step(positions, velocities, rng, reach=False)
        return self._cut_invalid(arrays)

    def step_in_reach(
        self,
        positions: np.ndarray,
        velocities: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
    ) -> ReachQuality:
        """:meth:`step` computed only for the pairs in reach (:mod:`channel.reach`).

        Every other ordered pair has its FER at the cap at every rate: it is not connected,
        and ARF puts it at its lowest rate, as the full computation does. The shadowing draw
        is the same (one per ordered pair), so both methods can be mixed on one model.
        """
        arrays, pairs = self._step(positions, velocities, rng, reach=True)
        return ReachQuality(n=self.n, pairs=pairs, sender=pairs // self.n,
                            receiver=pairs % self.n, **arrays)

    def _step(
        self,
        positions: np.ndarray,
        velocities: np.ndarray | None,
        rng: np.random.Generator | None,
        reach: bool,
    ) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """The one pipeline: over every pair, or (``reach``) over the pairs in reach."""
        pos = self._check_xyz(positions, "positions")
        vel = None if velocities is None else self._check_xyz(velocities, "velocities")
        distance = self._distance(pos)
        pr = self._received_power(distance, rng)
        field = self._interference_field(pr)
        pairs = self._in_reach(pr, field) if reach else None
        ps = _PairSet.of(self._p, pairs)
        distance, pr = ps.take(distance), ps.take(pr)
        snr, concurrent, compat_g = self._snr(ps, pr, field)
        doppler = self._doppler(ps, pos, vel, distance, snr)
        if self._p.compat_possible:
            profile = np.where(ps.is_g & compat_g, int(Profile.G_COMPAT), ps.profile)
        else:
            profile = ps.profile
        rate = self._current_rates(ps, snr, doppler)
        fer = self._fer(ps, rate, snr, doppler)
        self._store_rates(pairs, self._adapt(ps, rate, fer, snr, doppler))
        return self._quality(ps, distance, pr, snr, fer, rate, profile, concurrent,
                             self._any_concurrent(field), doppler), pairs

    def _check_xyz(self, array: np.ndarray, name: str) -> np.ndarray:
        a = np.asarray(array, dtype=float)
        if a.ndim != 2 or a.shape[0] != self.n or a.shape[1] not in (2, 3):
            raise ValueError(f"{name} must have shape ({self.n}, 2|3), got {a.shape}")
        return a

    def _current_rates(
        self, ps: _PairSet, snr: np.ndarray, doppler: np.ndarray | None
    ) -> np.ndarray:
        """The ARF rate each pair of ``ps`` uses at this step (new connections converge)."""
        if self._rate is None:
            return self._converge(ps, np.zeros(ps.size, dtype=np.int64), snr, doppler)
        return ps.take(self._rate)

    def _store_rates(self, pairs: np.ndarray | None, new: np.ndarray) -> None:
        """Keep the rates ARF chose for the next step. Pairs out of reach go to rate 0, what
        ARF does with a capped FER at every rate; only those that were in reach are touched."""
        if pairs is None:
            self._rate, self._reach = new, None
            return
        if self._rate is None:
            self._rate = np.zeros(self.n * self.n, dtype=np.int64)
        else:
            before = self._reach if self._reach is not None else np.flatnonzero(self._rate)
            self._rate[before] = 0
        self._rate[pairs] = new
        self._reach = pairs

    def _distance(self, pos: np.ndarray) -> np.ndarray:
        sq = np.empty((self.n, self.n))
        diff = np.empty((self.n, self.n))
        for c in range(pos.shape[1]):
            column = np.ascontiguousarray(pos[:, c])
            into = sq if c == 0 else diff  # the first square is the sum so far (0 + x is x)
            np.subtract.outer(column, column, out=into)
            np.multiply(into, into, out=into)
            if c:
                sq += diff
        np.sqrt(sq, out=sq)
        return np.maximum(sq, MIN_DISTANCE_M, out=sq).ravel()

    def _received_power(self, distance: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        env = self.environment
        if env.sigma_db > 0 and rng is None:
            raise ValueError("sigma > 0: pass a numpy Generator for the shadowing")
        pr = np.log10(distance)
        pr *= 10.0 * env.alpha
        np.subtract(self._p.base_pr, pr, out=pr)
        if env.sigma_db > 0:
            assert rng is not None
            shadow = rng.standard_normal(pr.shape[0])
            shadow *= env.sigma_db
            pr += shadow
        return pr

    def _interference_field(self, pr: np.ndarray) -> list[_Group] | None:
        """Per receiver and threshold group (§7): power below θ (noise) and count above θ.

        Every station interferes at every receiver, so this is the part that stays over all
        n² pairs; None when interference is off (or fewer than three nodes)."""
        if not self.interference or self.n < 3:
            return None
        n = self.n
        p_int = pr.reshape(n, n) + self._p.att  # [interferer, receiver]
        p_mw = np.exp(p_int * (math.log(10.0) / 10.0))
        field = []
        for theta in self._p.groups:
            above = p_int >= theta  # counts as a concurrent station, else as noise
            # p_mw·(not above): what np.where(above, 0, p_mw) gives (p_mw is finite and ≥ 0),
            # without a branch per pair (4× faster on a mask this irregular)
            below_mw = p_mw * ~above
            b_count = (np.count_nonzero(above & self._p.is_b_node[:, None], axis=0)
                       if self._p.compat_possible else None)
            field.append(_Group(above.ravel(), below_mw.ravel(), below_mw.sum(axis=0),
                                np.count_nonzero(above, axis=0), b_count, below_mw))
        return field

    def _any_concurrent(self, field: list[_Group] | None) -> bool:
        """Whether any ordered pair, the diagonal included, has a concurrent station: what
        picks the delay formula of every pair (Gupta's scale or none, §7), so both
        computations must answer it over all pairs. The diagonal never hears itself (A = −inf),
        so with one threshold group that is "some receiver hears a station above θ"."""
        if field is None:
            return False
        if len(field) == 1:
            return bool((field[0].count > 0).any())
        n = self.n
        group = self._p.group_pair.reshape(n, n)
        return any(bool(((g.count[None, :] - g.above.reshape(n, n) > 0) & (group == k)).any())
                   for k, g in enumerate(field))

    def _in_reach(self, pr: np.ndarray, field: list[_Group] | None) -> np.ndarray:
        """The pairs whose FER may be under the cap at some rate (:mod:`channel.reach`)."""
        if field is None:
            floor = np.full(self.n, max(self.environment.noise_dbm, STANDARD_NOISE_DBM))
        else:
            floor = np.min([receiver_floor(self._p.noise_mw, g.below_sum,
                                           g.below_dense.max(axis=0), STANDARD_NOISE_DBM)
                            for g in field], axis=0)
        return pairs_in_reach(pr, floor, self._p.cap_snr, self._p.valid)

    def _snr(
        self, ps: _PairSet, pr: np.ndarray, field: list[_Group] | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """SNR per pair, concurrent-station count and 'an 11b station is concurrent' flag.

        Pair (t, r) hears everything at r minus t's own term."""
        if field is None:
            n_eff = max(self.environment.noise_dbm, STANDARD_NOISE_DBM)
            zeros = np.zeros(ps.size, dtype=np.int64)
            return pr - n_eff, zeros, zeros.astype(bool)
        noise_int = np.empty(ps.size)
        concurrent = np.empty(ps.size, dtype=np.int64)
        b_concurrent = np.zeros(ps.size, dtype=np.int64) if self._p.compat_possible else None
        for g, group in enumerate(field):
            sel = None if len(field) == 1 else np.flatnonzero(ps.group == g)
            rx = ps.receiver if sel is None else ps.receiver[sel]
            flat = ps.pairs if sel is None else (sel if ps.pairs is None else ps.pairs[sel])
            above = group.above if flat is None else group.above[flat]
            below = group.below_mw if flat is None else group.below_mw[flat]
            part = slice(None) if sel is None else sel
            if flat is None:  # every pair: the receiver's sums broadcast over its column
                n = self.n
                np.subtract(group.below_sum, below.reshape(n, n), out=noise_int.reshape(n, n))
                np.subtract(group.count, above.reshape(n, n), out=concurrent.reshape(n, n))
            else:
                noise_int[part] = group.below_sum[rx] - below
                concurrent[part] = group.count[rx] - above
            if b_concurrent is not None:
                tx = ps.sender if sel is None else ps.sender[sel]
                b_concurrent[part] = group.b_count[rx] - (above & self._p.is_b_node[tx])
        compat_g = (b_concurrent > 0 if b_concurrent is not None
                    else np.zeros(ps.size, dtype=bool))
        total = self._p.noise_mw + np.maximum(noise_int, 0.0)
        n_eff = np.maximum(10.0 * np.log10(total), STANDARD_NOISE_DBM)
        return pr - n_eff, concurrent, compat_g

    def _doppler(
        self, ps: _PairSet, pos: np.ndarray, vel: np.ndarray | None, distance: np.ndarray,
        snr: np.ndarray,
    ) -> np.ndarray | None:
        """SNR loss (dB) on OFDM rates from the radial relative speed, or None if not needed."""
        if vel is None or not self._p.any_ofdm:
            return None
        tx, rx = ps.sender, ps.receiver
        radial = np.zeros(ps.size)
        for c in range(min(pos.shape[1], vel.shape[1])):
            radial += (pos[rx, c] - pos[tx, c]) * (vel[rx, c] - vel[tx, c])
        speed = np.abs(radial) / distance
        x = speed * ps.doppler_x
        return np.where(snr > 0, _DOPPLER_K * x * x * snr, 0.0)

    def _fer(
        self,
        ps: _PairSet,
        rate: np.ndarray,
        snr: np.ndarray,
        doppler: np.ndarray | None,
        idx: np.ndarray | None = None,
    ) -> np.ndarray:
        """FER of the pairs ``idx`` of ``ps`` (all when None) at rate indices ``rate``."""
        index = (ps.pair_off if idx is None else ps.pair_off[idx]) + rate
        s = snr if idx is None else snr[idx]
        if doppler is not None:
            d = doppler if idx is None else doppler[idx]
            s = s - np.where(self._p.ofdm_table.take(index), d, 0.0)
        f = self._p.fer_table.take(index)
        f -= s
        np.exp(f, out=f)  # F_ref
        m = self._p.uniform_m if self._p.uniform_m is not None else self._p.size_table.take(index)
        if self.compat is Compat.QOMET_1_3:
            f *= m
        elif self.compat is Compat.QOMET_2_1:  # integer exponent; F_ref ≤ 1 keeps the base ≥ 0
            f = 1.0 - (1.0 - np.minimum(f, 1.0)) ** m
        else:
            np.minimum(f, 1.0, out=f)
            with np.errstate(divide="ignore"):
                np.log1p(np.negative(f, out=f), out=f)
            f *= m
            np.expm1(f, out=f)
            np.negative(f, out=f)
        if self.compat is Compat.QOMET_2_1:
            np.maximum(f, 0.0, out=f)
        return np.minimum(f, MAX_ERROR_RATE, out=f)

    def _adapt(
        self, ps: _PairSet, rate: np.ndarray, fer: np.ndarray, snr: np.ndarray,
        doppler: np.ndarray | None,
    ) -> np.ndarray:
        """ARF (§5): the rate index every pair uses at the next step."""
        new = rate.copy()
        # F² > 0.5 ⇔ F > √0.5 and (1 − F)^10 > 0.5 ⇔ F < 1 − 0.5^(1/10): compare F directly
        # (rates of pairs that cannot talk are never used: their ΔQ is cut)
        down = np.flatnonzero((fer > _DOWN_FER) & (rate > 0))
        up = np.flatnonzero((fer < _UP_FER) & (rate < ps.top))
        if up.size:
            f_next = self._fer(ps, rate[up] + 1, snr, doppler, up)
            new[up[f_next < ARF_KEEP]] += 1
        if down.size:  # step down to the highest lower rate with F² < 0.5, else the lowest
            width = self._p.ladder
            ladder = np.arange(width)
            f_low = self._fer(ps, np.tile(ladder, down.size), snr, doppler,
                              np.repeat(down, width))
            f_low = f_low.reshape(down.size, width)
            ok = (f_low * f_low < ARF_DOWN) & (ladder[None, :] < rate[down][:, None])
            highest = width - 1 - np.argmax(ok[:, ::-1], axis=1)
            new[down] = np.where(ok.any(axis=1), highest, 0)
        return new

    def _converge(
        self, ps: _PairSet, rate: np.ndarray, snr: np.ndarray, doppler: np.ndarray | None
    ) -> np.ndarray:
        """A new connection starts at the lowest rate and adapts in place until stable."""
        for _ in range(INITIAL_RATE_ITERATIONS):
            new = self._adapt(ps, rate, self._fer(ps, rate, snr, doppler), snr, doppler)
            if np.array_equal(new, rate):
                break
            rate = new
        return rate

    def _quality(
        self,
        ps: _PairSet,
        distance: np.ndarray,
        pr: np.ndarray,
        snr: np.ndarray,
        fer: np.ndarray,
        rate: np.ndarray,
        profile: np.ndarray,
        concurrent: np.ndarray,
        any_concurrent: bool,
        doppler: np.ndarray | None,
    ) -> dict[str, np.ndarray]:
        """MAC-level ΔQ (§4, §6) at the current rates, plus the lowest-rate loss."""
        t = self.tables
        num_retr, loss, d_avg, j_avg = self._mac_all(fer, profile * MAX_RATES + rate)
        if self._p.scale_table is not None and any_concurrent:
            scale = self._p.scale_table.take(concurrent) / 1000.0
            variable_ms, jitter_ms = d_avg * scale, j_avg * scale
        else:
            variable_ms, jitter_ms = d_avg / 1000.0, j_avg / 1000.0
        return {
            "distance": distance,
            "pr": pr,
            "snr": snr,
            "fer": fer,
            "num_retr": num_retr,
            "op_rate": t.rates.ravel().take(ps.std_code + rate),
            "loss": loss,
            "delay_ms": ps.internal_ms + variable_ms,
            "jitter_ms": jitter_ms,
            "bandwidth_bps": (self.packet_size * 8e3) / variable_ms,
            "loss_lowest_rate": self._lowest_rate_loss(ps, loss, rate, snr, doppler),
            "concurrent": concurrent,
        }

    def _mac_all(self, fer: np.ndarray, code: np.ndarray) -> tuple[np.ndarray, ...]:
        """:meth:`_mac` for every pair, from tables for pairs at the FER cap when most are."""
        live = np.flatnonzero(fer < MAX_ERROR_RATE)
        if 2 * live.size >= fer.shape[0]:  # mostly in range: compute every pair
            return self._mac(fer, code)[:4]
        # mostly out of range: a capped pair's ΔQ only depends on (profile, rate)
        outputs = tuple(table.take(code) for table in self._capped[:4])
        if live.size:
            for out, values in zip(outputs, self._mac(fer[live], code[live])[:4], strict=True):
                out[live] = values
        return outputs

    def _lowest_rate_loss(
        self, ps: _PairSet, loss: np.ndarray, rate: np.ndarray, snr: np.ndarray,
        doppler: np.ndarray | None,
    ) -> np.ndarray:
        """Loss rate every pair would have at its lowest rate (what :func:`connected` tests)."""
        lowest = loss.copy()
        above = np.flatnonzero(rate)
        if above.size:
            zeros = np.zeros(above.size, dtype=rate.dtype)
            lowest[above] = _power(self._fer(ps, zeros, snr, doppler, above),
                                   self.tables.transmissions)
        return lowest

    def _mac(self, fer: np.ndarray, code: np.ndarray) -> tuple[np.ndarray, ...]:
        """Retransmissions, loss, D_avg and J_avg (µs), and Σ|D_i − D_avg|F^i, at FER ``fer``.

        ``code`` = profile·R + rate index. D_i = (i+1)·frame + backoff_i, so D_avg and the
        retransmission count are polynomials in F sharing Q = Σ_{i=0}^{r−2} (i+1)F^i.
        """
        t = self.tables
        n_tx, r = t.transmissions, t.transmissions - 1
        single = self._p.single_profile
        if single is None:
            profile = code // MAX_RATES
            backoff = [t.backoff_us[:, i].take(profile) for i in range(n_tx)]
            extra = t.jitter_extra.take(profile)
        else:
            backoff, extra = list(t.backoff_us[single]), t.jitter_extra[single]
        frame = t.frame_us.ravel().take(code)
        powers = {1: fer}
        for i in range(2, n_tx + 1):
            powers[i] = powers[i - 1] * fer
        q = _polynomial(list(range(1, r)), fer)
        one_minus = 1.0 - fer
        num_retr = one_minus * (fer * q)  # (1 − F)·Σ_{i=1}^{r−1} i·F^i + r·F^r
        num_retr += r * powers[r]
        q += r * powers[r - 1]
        q += (r + 1) * powers[r]  # now Σ_{i=0}^{r} (i+1)·F^i
        k_norm = one_minus / (1.0 - powers[n_tx])
        d_avg = frame * q
        d_avg += _polynomial(backoff, fer)
        d_avg *= k_norm
        j_sum = self._jitter_sum(d_avg, frame, backoff, powers, code)
        j_avg = k_norm * (j_sum + extra)
        return num_retr, powers[n_tx], d_avg, j_avg, j_sum

    def _jitter_sum(
        self, d_avg: np.ndarray, frame: np.ndarray, backoff: list, powers: dict, code: np.ndarray
    ) -> np.ndarray:
        """Σ_i |D_i − D_avg|·F^i without a loop over i for most pairs.

        D_avg is the F^i-weighted mean of the increasing D_i, so the signed deviations sum to 0
        and the sum is 2·Σ_{D_i < D_avg}(D_avg − D_i)F^i: the i = 0 term always, the others only
        where D_avg > D_1 (high FER; pairs at the FER cap take a precomputed value).
        """
        j_sum = d_avg - frame
        j_sum -= backoff[0]
        j_sum *= 2.0
        deep = np.flatnonzero(d_avg > 2.0 * frame + backoff[1])
        if deep.size and self._capped is not None:
            at_cap = powers[1][deep] >= MAX_ERROR_RATE
            capped = deep[at_cap]
            j_sum[capped] = self._capped[4].take(code[capped])
            deep = deep[~at_cap]
        if deep.size:
            d, fr = d_avg[deep], frame[deep]
            extra_sum = np.zeros(deep.size)
            for i in range(1, len(backoff)):
                b = backoff[i] if np.ndim(backoff[i]) == 0 else backoff[i][deep]
                power = powers[i][deep] if i > 1 else powers[1][deep]
                extra_sum += np.maximum(d - ((i + 1) * fr + b), 0.0) * power
            j_sum[deep] += 2.0 * extra_sum
        return j_sum

    def _cut_invalid(self, arrays: dict[str, np.ndarray]) -> PairQuality:
        cut = {"pr": -np.inf, "snr": -np.inf, "fer": 1.0, "num_retr": 0.0, "op_rate": 0.0,
               "loss": 1.0, "delay_ms": 0.0, "jitter_ms": 0.0, "bandwidth_bps": 0.0,
               "loss_lowest_rate": 1.0, "concurrent": 0}
        idx = self._p.invalid_idx
        shaped = {}
        for name, values in arrays.items():
            if idx.size and name in cut:
                values[idx] = cut[name]
            shaped[name] = values.reshape(self.n, self.n)
        return PairQuality(**shaped)
