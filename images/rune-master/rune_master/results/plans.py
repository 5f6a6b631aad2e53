"""``plans.jsonl``: each robot's planned trajectory whenever it changed, as the Map Manager
reported it to the master (``WorldReport.plans``). The robots' own logs do not hold their
waypoints, so this is what lets a results folder alone draw the plans (``rune export --mcap``).
One line a step in which any plan changed: ``{"step": k, "t": t_k, "plans": {robot: [[t, x,
y], …]}}`` (an empty list: the robot has no plan now)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO

PLANS_FILE = "plans.jsonl"


class PlanLog:
    """Appends the changed plans of each step; the file is made at the first change."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: IO[str] | None = None
        self.skipped = 0  # steps whose plans held a number that is not finite
        self.error: str | None = None  # why nothing more is written

    def write(self, step: int, t: float,
              plans: Mapping[str, Sequence[Sequence[float]]] | None) -> None:
        """Called by the run once a step: never raises (a disk that fails loses the plans,
        said in :attr:`error`, not the step)."""
        if not plans or self.error is not None:
            return
        try:
            self._write(step, t, plans)
        except OSError as e:
            self.error = f"{self.path}: {e.strerror or e}"

    def _write(self, step: int, t: float,
               plans: Mapping[str, Sequence[Sequence[float]]]) -> None:
        if self._file is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("a", encoding="utf-8", buffering=1 << 16)
        doc = {"step": step, "t": t, "plans": {r: [list(map(float, w)) for w in ws]
                                               for r, ws in sorted(plans.items())}}
        try:
            line = json.dumps(doc, separators=(",", ":"), allow_nan=False)
        except ValueError:  # a waypoint that is not a finite number: not a plan to draw
            self.skipped += 1
            return
        self._file.write(line + "\n")

    def close(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            except OSError as e:
                self.error = self.error or f"{self.path}: {e.strerror or e}"
            self._file = None
