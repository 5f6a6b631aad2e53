"""A run's capture (docs/capture.md): the packets of the robots its ``capture:`` names, on the
taps the site opens for them, and the ΔQ the model gave each of their pairs, step by step.

The taps themselves are the site's (where the robots' namespaces and the shaper are:
:meth:`rune_master.site.node.NodeWork.prepare`); this keeps the file, stamps it with each
step, and writes ``capture.json`` beside it at the end, for the summary's fidelity check
(:func:`rune_master.results.capture.capture_summary`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from channel.capture.capture import Capture
from channel.deltaq import DeltaQMatrix
from runespace.scenario import Capture as CaptureSpec

CAPTURE_FILE = "capture.pcapng"
CAPTURE_INFO = "capture.json"


class RunCapture:
    """The capture of one run: ``sink`` takes the taps; :meth:`step` each step; :meth:`close`."""

    def __init__(self, spec: CaptureSpec, folder: Path) -> None:
        self.spec = spec
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.sink = Capture(folder / CAPTURE_FILE, spec.snaplen)
        self._index: tuple[tuple[str, ...], np.ndarray] | None = None
        self._steps: list[int] = []
        self._pairs: list[list[list]] = []  # per step: [i, j, loss, delay ms] of linked pairs

    def step(self, k: int, t: float, matrix: DeltaQMatrix | None) -> None:
        """Step ``k`` (emulated ``t``) is in force: the packets from now carry it, and the
        model's ΔQ of every linked captured pair at it is kept (the others are cut: loss 1)."""
        self.sink.stamp(k, t)
        if matrix is None:
            return
        if self._index is None or self._index[0] != matrix.nodes:
            position = {n: i for i, n in enumerate(matrix.nodes)}
            self._index = (matrix.nodes, np.array([position[s] for s in self.spec.spaces
                                                   if s in position], dtype=np.int64))
        idx = self._index[1]
        block = np.ix_(idx, idx)
        # the linked pairs only (a cut pair's loss is 1): what is kept grows with the links
        i, j = np.nonzero(matrix.linked[block])
        self._steps.append(k)
        self._pairs.append([[int(a), int(b), round(float(loss), 6), round(float(delay), 4)]
                            for a, b, loss, delay in zip(i, j, matrix.loss[block][i, j],
                                                         matrix.delay_ms[block][i, j],
                                                         strict=True)])

    def close(self, addresses: Mapping[str, str]) -> dict:
        """The file closed (every tap too), ``capture.json`` written; returns its stats.
        ``addresses``: each captured robot's experiment-network address."""
        self.sink.close()
        stats = self.sink.stats()
        spaces = [s for s in self.spec.spaces if self._index is None or s in self._index[0]]
        info = {"file": CAPTURE_FILE, "spaces": spaces, "taps": list(self.spec.taps),
                "snaplen": self.spec.snaplen,
                "addresses": {s: addresses[s] for s in spaces if s in addresses},
                "stats": {k: v for k, v in stats.items() if k != "file"},
                # per step, each linked captured pair (indices into spaces) and its ΔQ
                "model": {"steps": self._steps, "linked": self._pairs}}
        (self.folder / CAPTURE_INFO).write_text(json.dumps(info))
        return stats
