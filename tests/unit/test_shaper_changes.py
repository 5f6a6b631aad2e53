"""LinkChanges (changes over the links only) against diffing two whole quantised steps."""

from __future__ import annotations

import numpy as np
import pytest

from channel.deltaq import DeltaQMatrix
from channel.shaper.base import quantise_step
from channel.shaper.batch import CUT_ROW
from channel.shaper.changes import LinkChanges


def random_step(rng: np.random.Generator, nodes: tuple[str, ...], with_links: bool,
                ) -> DeltaQMatrix:
    n = len(nodes)
    linked = rng.random((n, n)) < 0.3
    np.fill_diagonal(linked, False)
    # coarse values so that many pairs keep their quantised ΔQ from one step to the next
    loss = rng.choice([0.0, 0.01, 0.5, 0.9996, 1.0], (n, n))
    delay = rng.choice([0.0, 1.23, 7.0], (n, n))
    jitter = rng.choice([0.0, 0.4], (n, n))
    bandwidth = rng.choice([0.0, 1e6, 5.5e6], (n, n))
    # what an unlinked pair holds does not matter (it is CUT), even a value no link may have
    loss[~linked] = rng.choice([np.nan, 2.0, 0.1], int((~linked).sum()))
    links = np.flatnonzero(linked) if with_links else None
    return DeltaQMatrix(nodes, loss, delay, jitter, bandwidth, linked, links=links)


@pytest.mark.parametrize("with_links", [True, False])
def test_changes_are_those_of_two_whole_quantised_steps(with_links: bool) -> None:
    rng = np.random.default_rng(3)
    nodes = tuple(f"rb{i:02d}" for i in range(12))
    changes = LinkChanges()
    before = np.tile(CUT_ROW, (len(nodes), len(nodes), 1))
    total = 0
    for _ in range(40):
        matrix = random_step(rng, nodes, with_links)
        whole = quantise_step(matrix)
        want = np.flatnonzero((whole != before).any(axis=2))
        flats, rows = changes.step(matrix)
        assert np.array_equal(flats, want)
        assert np.array_equal(rows, whole.reshape(-1, len(CUT_ROW))[want])
        before = whole
        total += flats.size
    assert total > 0


def test_other_nodes_start_again_from_every_pair_cut() -> None:
    rng = np.random.default_rng(4)
    changes = LinkChanges()
    first = random_step(rng, ("a", "b", "c"), True)
    changes.step(first)
    again = DeltaQMatrix(("x", "y", "z"), first.loss, first.delay_ms, first.jitter_ms,
                         first.bandwidth_bps, first.linked, links=first.links)
    flats, _ = changes.step(again)
    whole = quantise_step(again)
    assert np.array_equal(flats, np.flatnonzero(whole[..., 0].ravel() == 0))
