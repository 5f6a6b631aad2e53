"""ΔQ: the network quality degradation of one ordered pair, as QOMET defines it.

This is the one record the model produces and the shapers consume, per pair (:class:`DeltaQ`)
and for a whole step (:class:`DeltaQMatrix`); nothing else defines it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class DeltaQ:
    """Quality degradation from one sender to one receiver during one step.

    ``loss`` is a probability in [0, 1] (netem wants percent: the shaper multiplies by 100);
    a pair with ``loss >= 1`` has no link and passes nothing.
    """

    loss: float
    delay_ms: float
    jitter_ms: float
    bandwidth_bps: float

    @property
    def cut(self) -> bool:
        """True when the pair has no link at all (out of range, or cut by the user)."""
        return self.loss >= 1.0 or self.bandwidth_bps <= 0.0


#: A pair the shaper must block completely.
NO_LINK = DeltaQ(loss=1.0, delay_ms=0.0, jitter_ms=0.0, bandwidth_bps=0.0)


@dataclass(frozen=True)
class DeltaQMatrix:
    """One step's ΔQ of every ordered pair of ``nodes``: n×n arrays indexed [sender, receiver].

    ``linked`` is False where a pair has no link at all (out of range, no CONDUIT, or cut by
    the user), whatever the other arrays say. This is what the master hands the shaper each
    step, taken once so that the shaper and the Map Manager's neighbour news see the same.
    """

    nodes: tuple[str, ...]
    loss: np.ndarray
    delay_ms: np.ndarray
    jitter_ms: np.ndarray
    bandwidth_bps: np.ndarray
    linked: np.ndarray  # bool
    #: the flat indices (i·n + j, ascending) of the linked pairs, when the maker knows them
    #: (the master's :func:`layered` does): what follows reads them instead of n² flags
    links: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.nodes)
        for name in ("loss", "delay_ms", "jitter_ms", "bandwidth_bps", "linked"):
            if np.shape(getattr(self, name)) != (n, n):
                raise ValueError(f"ΔQ matrix {name} is {np.shape(getattr(self, name))}, "
                                 f"nodes are {n}")

    def delta_q(self, src: str, dst: str) -> DeltaQ:
        i, j = self.nodes.index(src), self.nodes.index(dst)
        if not self.linked[i, j]:
            return NO_LINK
        return DeltaQ(float(self.loss[i, j]), float(self.delay_ms[i, j]),
                      float(self.jitter_ms[i, j]), float(self.bandwidth_bps[i, j]))

    def connected_pairs(self) -> list[tuple[str, str]]:
        """Ordered pairs that have a link, by name."""
        n = len(self.nodes)
        i, j = np.nonzero(self.linked) if self.links is None else divmod(self.links, n)
        return [(self.nodes[a], self.nodes[b]) for a, b in zip(i.tolist(), j.tolist(),
                                                                strict=True)]

    def link_flats(self) -> np.ndarray:
        """The linked pairs' flat indices (i·n + j, ascending)."""
        return self.links if self.links is not None else np.flatnonzero(self.linked)
