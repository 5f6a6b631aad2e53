"""Results of one run: ``summary.json`` and the thesis' figures, from the results folder alone.

``rune run`` calls :func:`write_results` when a run has ended and been torn down;
``python -m rune_master.results RESULTS_DIR …`` does the same again for folders already made
(and, with ``--compare``, draws Figure 7.1 across runs, e.g. one scenario with algorithms 1
and 2). The parts: :mod:`.files` reads a folder, :mod:`.summary` computes the numbers (pure),
:mod:`.plots` draws them.
"""

from __future__ import annotations

import json
from pathlib import Path

from rune_master.results.files import ResultsError, RunFiles, load_run
from rune_master.results.summary import summarize

__all__ = ["ResultsError", "RunFiles", "load_run", "summarize", "write_results"]


def write_results(folder: Path, plots: bool = True) -> dict:
    """Write ``summary.json`` (and the PNGs) into a results folder; returns the summary."""
    files = load_run(Path(folder))
    summary = summarize(files)
    if plots:
        from rune_master.results.plots import draw_all

        summary["plots"] = [p.name for p in draw_all(files, summary)]
    (files.folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n",
                                               encoding="utf-8")
    return summary
