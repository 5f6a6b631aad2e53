"""A step's quantised changes computed over its links only, not over every ordered pair.

``quantise_step`` and a comparison of n² rows cost O(n²) a step however few pairs can talk
(28 ms at 1,000 robots). Every pair without a link is ``CUT`` (``spec.CUT``), so only the pairs
linked now or linked at the last step can have changed: :class:`LinkChanges` quantises those
(``batch.quantise_arrays``, the one rule) and compares them with what it kept of the last step,
in time that grows with the links. It reads the matrix's ``links`` (the master's
:func:`rune_master.step.deltaq.layered` gives them) or finds them in ``linked``.

The result is, pair for pair, what comparing two consecutive ``quantise_step`` outputs gives
(``tests/unit/test_shaper_changes.py``).
"""

from __future__ import annotations

import numpy as np

from channel.deltaq import DeltaQMatrix
from channel.shaper.batch import CUT_ROW, quantise_arrays


class LinkChanges:
    """The quantised ΔQ of the linked pairs of the last step, and what each new step changes."""

    def __init__(self) -> None:
        self.nodes: tuple[str, ...] | None = None
        self._flats = np.zeros(0, dtype=np.int64)  # linked and not CUT at the last step
        self._rows = np.zeros((0, len(CUT_ROW)), dtype=np.int64)

    def step(self, matrix: DeltaQMatrix) -> tuple[np.ndarray, np.ndarray]:
        """The pairs whose quantised ΔQ differs from the last step's (flat indices i·n + j,
        ascending) and their new quantised rows (``batch.FIELDS``). The first step, or one
        over other nodes, compares with every pair CUT (what a shaper starts from)."""
        if matrix.nodes != self.nodes:
            self.nodes = matrix.nodes
            self._flats = np.zeros(0, dtype=np.int64)
            self._rows = np.zeros((0, len(CUT_ROW)), dtype=np.int64)
        links = matrix.link_flats()
        rows = quantise_arrays(*(getattr(matrix, name).ravel()[links]
                                 for name in ("loss", "delay_ms", "jitter_ms", "bandwidth_bps")))
        candidates = np.union1d(self._flats, links)
        new = np.tile(CUT_ROW, (candidates.size, 1))
        new[np.searchsorted(candidates, links)] = rows
        old = np.tile(CUT_ROW, (candidates.size, 1))
        old[np.searchsorted(candidates, self._flats)] = self._rows
        changed = np.flatnonzero((new != old).any(axis=1))
        shaped = rows[:, 0] == 0
        self._flats, self._rows = links[shaped], rows[shaped]
        return candidates[changed], new[changed]
