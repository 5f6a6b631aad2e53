"""The ΔQ table of one experiment: ΔQ of every ordered robot pair, step by step.

It owns the QOMET model instance (with its per-pair rate state), the overrides, and the CONDUIT
rule on the experiment network: a pair no CONDUIT connects has no link at all, whatever the radio
says. Overrides come in two layers that the shaper and the Map Manager see alike: the user's
(``PUT /links/{src}/{dst}``, a whole ΔQ, until ``DELETE``), then the faults' (a partition, an
isolation, a link fault: some fields of some pairs, keyed by the fault, until it heals), so a
fault that heals never undoes a user's override. A robot out of the run (failed, killed) is
silenced: its radio is off, every pair to or from it is cut. What it hands on is, per
sender, the row of ΔQ the shaper applies, and the connected pairs the Map Manager turns into
detect/disappear-neighbourhood messages (the one definition: :func:`channel.connected`).

A step's ΔQ is :meth:`DeltaQTable.step` (the radio at the step's positions, then
:func:`layered`): the one sequence, which the step engine runs and the replay
(:mod:`rune_master.view.replay`) runs again on the logged positions.

The radio is computed for the pairs in reach only (:meth:`channel.WlanModel.step_in_reach`,
:mod:`channel.reach`), and the layers work on those pairs plus the few the user or a fault
names: every other pair has no link, so a step costs what its links cost, not n².
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from channel import WlanModel, connected
from channel.deltaq import NO_LINK, DeltaQ, DeltaQMatrix
from channel.model import ReachQuality
from channel.radio import Environment, Radio, Standard
from rune_master.definitions import Scenario


def wlan_model(scenario: Scenario, nodes: Sequence[str]) -> WlanModel:
    """The scenario's environment and radio, one radio per robot, as a QOMET model."""
    env = scenario.environment
    radio = Radio(pt_dbm=env.radio.pt_dbm, antenna_gain_dbi=env.radio.antenna_gain_dbi,
                  adapter=env.radio.adapter, standard=Standard.parse(env.radio.standard),
                  channel=env.radio.channel, internal_delay_ms=env.radio.internal_delay_ms)
    environment = Environment(alpha=env.alpha, sigma_db=env.sigma, wall_db=env.wall_db,
                              noise_dbm=env.noise_dbm)
    return WlanModel([radio] * len(nodes), environment, packet_size=env.radio.packet_size,
                     interference=env.interference)


class DeltaQTable:
    def __init__(self, model: WlanModel, nodes: Sequence[str],
                 conduits: Mapping[str, Sequence[str]], rng: np.random.Generator) -> None:
        self.model = model
        self.nodes = tuple(nodes)
        self.index = {name: i for i, name in enumerate(self.nodes)}
        self.peers = {src: tuple(p for p in conduits.get(src, ()) if p in self.index)
                      for src in self.nodes}
        self._conduit = np.zeros((len(self.nodes), len(self.nodes)), dtype=bool)
        for src, dsts in self.peers.items():
            self._conduit[self.index[src], [self.index[d] for d in dsts]] = True
        self.rng = rng
        self.overrides: dict[tuple[str, str], DeltaQ] = {}
        #: fault id → the pairs it holds and the ΔQ fields it forces on them (the later fault
        #: wins a field). Arrays: a partition of 1,000 robots holds up to 500,000 ordered pairs,
        #: which as Python objects the collector would walk through at every full collection.
        self.fault_overrides: dict[str, Forced] = {}
        self.silenced: frozenset[str] = frozenset()
        self._forced_cache: tuple[tuple, Forced] | None = None
        self.quality: ReachQuality | None = None

    def step(self, positions: Mapping[str, tuple[float, float]],
             velocities: Mapping[str, tuple[float, float]], out: Iterable[str] = (),
             rng: np.random.Generator | None = None) -> DeltaQMatrix:
        """One step's ΔQ: the robots ``out`` of the run silenced, the radio at these ground-truth
        positions (one model call; the shadowing drawn from ``rng``, by default the run's
        stream), every layer over it (:func:`layered`)."""
        self.silence(out)
        self.update(positions, velocities, rng)
        return self.snapshot()

    def update(self, positions: Mapping[str, tuple[float, float]],
               velocities: Mapping[str, tuple[float, float]],
               rng: np.random.Generator | None = None) -> None:
        """Recompute ΔQ of every pair at these ground-truth positions (one model call a step)."""
        pos = np.array([positions.get(n, (np.nan, np.nan)) for n in self.nodes], dtype=float)
        # A robot that has left the field (docked) is parked far away: it reaches nobody.
        pos[np.isnan(pos).any(axis=1)] = 1e9
        vel = np.array([velocities.get(n, (0.0, 0.0)) for n in self.nodes], dtype=float)
        self.quality = self.model.step_in_reach(pos, vel, rng if rng is not None else self.rng)

    def delta_q(self, src: str, dst: str) -> DeltaQ:
        """The ΔQ the shaper applies from ``src`` to ``dst`` now (what :meth:`snapshot` has)."""
        if src in self.silenced or dst in self.silenced:
            return NO_LINK
        if (src, dst) in self.overrides:
            dq = self.overrides[(src, dst)]
        elif dst not in self.peers.get(src, ()) or self.quality is None:
            dq = NO_LINK
        else:
            dq = self.quality.delta_q(self.index[src], self.index[dst])
        forced = self._forced().fields_of(self.index[src] * len(self.nodes) + self.index[dst])
        if forced:
            return DeltaQ(**{**dataclasses.asdict(dq), **forced})
        return dq

    def row(self, src: str) -> dict[str, DeltaQ]:
        """One sender's row, keyed by the peers its CONDUITs allow."""
        return {dst: self.delta_q(src, dst) for dst in self.peers[src]}

    def linked(self) -> np.ndarray:
        """n×n: True where a pair has a link now (radio, conduit, overrides, faults agree)."""
        return self.snapshot().linked if self.quality is not None \
            else np.zeros_like(self._conduit)

    def _forced(self) -> Forced:
        """Every pair a fault holds, with its fields (faults in the order they were set; the
        later fault wins a field), merged once when the faults change, not every step."""
        key = tuple((fid, id(pairs)) for fid, pairs in self.fault_overrides.items())
        if self._forced_cache is None or self._forced_cache[0] != key:
            self._forced_cache = (key, Forced.merge(list(self.fault_overrides.values())))
        return self._forced_cache[1]

    def connected_pairs(self) -> list[tuple[str, str]]:
        """Ordered pairs that are connected now, by name (for the Map Manager)."""
        return self.snapshot().connected_pairs() if self.quality is not None else []

    def snapshot(self) -> DeltaQMatrix:
        """This step's ΔQ as arrays, overrides in (the shaper's fast path: no per-pair Python
        objects). Taken on the event loop once per step, then handed to the shaper's thread: a
        copy, so an override set meanwhile (``PUT /links``) takes effect at the next step
        instead of changing the table under the shaper's feet, and the Map Manager's connected
        pairs come from the same arrays the shaper applied."""
        if self.quality is None:
            raise RuntimeError("no ΔQ yet: update() first")
        overrides = {(self.index[s], self.index[d]): dq for (s, d), dq in self.overrides.items()}
        return layered(self.quality, self.nodes, self._conduit, overrides, self._forced(),
                       [self.index[n] for n in self.silenced])

    def set_override(self, src: str, dst: str, dq: DeltaQ) -> None:
        self._check(src, dst)
        self.overrides[(src, dst)] = dq

    def clear_override(self, src: str, dst: str) -> bool:
        self._check(src, dst)
        return self.overrides.pop((src, dst), None) is not None

    def set_fault(self, fault: str, pairs: Mapping[tuple[str, str], Mapping[str, float]]) -> None:
        """A fault's fields on these ordered pairs, until :meth:`clear_fault`."""
        for pair in pairs:
            self._check(*pair)
        self.fault_overrides[fault] = Forced.of(pairs, self.index)

    def clear_fault(self, fault: str) -> bool:
        return self.fault_overrides.pop(fault, None) is not None

    def silence(self, robots: Iterable[str]) -> None:
        """Robots out of the run: every pair to or from them is cut from now on."""
        self.silenced = frozenset(r for r in robots if r in self.index)

    def _check(self, src: str, dst: str) -> None:
        for name in (src, dst):
            if name not in self.index:
                raise KeyError(f"no robot {name!r} in this experiment")


def layered(quality: ReachQuality, nodes: Sequence[str], conduit: np.ndarray,
            overrides: Mapping[tuple[int, int], DeltaQ],
            forced: Forced,
            silenced: Iterable[int]) -> DeltaQMatrix:
    """One step's ΔQ matrix from the radio's ``quality``, in the order the layers stack: the
    CONDUITs (no conduit, no link, whatever the radio says), the user's overrides (a whole ΔQ),
    the faults' forced fields (each may only take a link away), the robots out of the run (no
    radio). Pure: it copies what it is given.

    The layers work on the pairs in reach and the pairs an override names (every other pair
    has no link: loss 1, nothing else); the matrix's dense arrays are filled from those, and
    its ``links`` are the linked pairs, so what comes after needs no pass over n² pairs."""
    n = len(nodes)
    named = np.array([i * n + j for i, j in overrides], dtype=np.int64)
    extra = np.setdiff1d(named, quality.pairs)  # overridden pairs out of reach
    pairs = np.concatenate([quality.pairs, extra])
    order = np.argsort(pairs, kind="stable") if extra.size else None

    def column(values: np.ndarray, fill: float) -> np.ndarray:
        out = np.concatenate([values, np.full(len(extra), fill)])
        return out if order is None else out[order]

    loss, delay = column(quality.loss, 1.0), column(quality.delay_ms, 0.0)
    jitter, bandwidth = column(quality.jitter_ms, 0.0), column(quality.bandwidth_bps, 0.0)
    fields = {"loss": loss, "delay_ms": delay, "jitter_ms": jitter, "bandwidth_bps": bandwidth}
    linked = np.concatenate([connected(quality), np.zeros(len(extra), dtype=bool)])
    if order is not None:
        pairs, linked = pairs[order], linked[order]
    linked &= conduit.ravel()[pairs]

    def at(i: int, j: int) -> int | None:
        k = int(np.searchsorted(pairs, i * n + j))
        return k if k < pairs.size and pairs[k] == i * n + j else None

    for (i, j), dq in overrides.items():
        k = at(i, j)
        assert k is not None  # every override's pair was added above
        loss[k], delay[k], jitter[k], bandwidth[k] = (dq.loss, dq.delay_ms, dq.jitter_ms,
                                                      dq.bandwidth_bps)
        linked[k] = not dq.cut
    if forced.flats.size and pairs.size:
        # looked up from the step's pairs (a few a robot), however many pairs the faults hold:
        # a pair out of reach and not overridden has no link for a fault to take away
        at_fault = np.minimum(np.searchsorted(forced.flats, pairs), forced.flats.size - 1)
        k = np.flatnonzero(forced.flats[at_fault] == pairs)
        values = forced.values[at_fault[k]]
        for c, name in enumerate(FIELDS):
            sets = ~np.isnan(values[:, c])
            fields[name][k[sets]] = values[sets, c]
        # a fault only takes a link away: fields it leaves keep the radio's (out of range
        # stays cut), and one that cuts (loss 1, no bandwidth) ends the link (DeltaQ.cut)
        linked[k] &= ~((loss[k] >= 1.0) | (bandwidth[k] <= 0.0))
    gone = np.zeros(n, dtype=bool)
    gone[list(silenced)] = True
    if gone.any():
        off = gone[pairs // n] | gone[pairs % n]
        linked[off], loss[off], bandwidth[off] = False, 1.0, 0.0
    dense = {"loss": np.ones(n * n)}
    for name in ("delay_ms", "jitter_ms", "bandwidth_bps"):
        dense[name] = np.zeros(n * n)
    for name, values in fields.items():
        dense[name][pairs] = values
    linked_dense = np.zeros(n * n, dtype=bool)
    linked_dense[pairs] = linked
    return DeltaQMatrix(tuple(nodes), *(dense[name].reshape(n, n) for name in fields),
                        linked_dense.reshape(n, n), links=pairs[linked])


FIELDS = ("loss", "delay_ms", "jitter_ms", "bandwidth_bps")


@dataclass(frozen=True)
class Forced:
    """The faults' fields over the pairs they hold: flat pair indices (ascending) and one row
    of :data:`FIELDS` each, NaN where no fault forces that field."""

    flats: np.ndarray
    values: np.ndarray

    @classmethod
    def merge(cls, parts: Sequence[Forced]) -> Forced:
        """Several faults' fields, in the order they were set: the later one wins a field."""
        if not parts:
            return cls(np.zeros(0, dtype=np.int64), np.zeros((0, len(FIELDS))))
        flats = np.concatenate([p.flats for p in parts])
        values = np.concatenate([p.values for p in parts])
        merged = np.unique(flats)
        out = np.full((merged.size, len(FIELDS)), np.nan)
        for c in range(len(FIELDS)):
            sets = np.flatnonzero(~np.isnan(values[:, c]))[::-1]  # the last set first
            which, first = np.unique(flats[sets], return_index=True)
            out[np.searchsorted(merged, which), c] = values[sets[first], c]
        return cls(merged, out)

    @classmethod
    def of(cls, pairs: Mapping[tuple[str, str], Mapping[str, float]],
           index: Mapping[str, int]) -> Forced:
        """One fault's fields on its pairs (by robot name; ``index``: name → matrix index)."""
        n = len(index)
        flats = np.fromiter((index[a] * n + index[b] for a, b in pairs), dtype=np.int64,
                            count=len(pairs))
        values = np.full((len(pairs), len(FIELDS)), np.nan)
        for c, name in enumerate(FIELDS):
            values[:, c] = [f.get(name, np.nan) for f in pairs.values()]
        order = np.argsort(flats, kind="stable")
        return cls(flats[order], values[order])

    def fields_of(self, flat: int) -> dict[str, float]:
        """The fields forced on one pair (none: an empty dict)."""
        k = int(np.searchsorted(self.flats, flat))
        if k == self.flats.size or self.flats[k] != flat:
            return {}
        return {name: float(v) for name, v in zip(FIELDS, self.values[k], strict=True)
                if not np.isnan(v)}
