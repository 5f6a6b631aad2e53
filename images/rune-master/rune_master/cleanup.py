"""Teardown by label: what ``rune down`` and ``make down`` do.

It needs no state from a master that may have died: everything the testbed made is found by its
labels (:mod:`rune_master.labels`), and removed in the order :meth:`DockerRuntime.remove` gives.
"""

from __future__ import annotations

import docker

from rune_master.containers import DockerRuntime, Progress, Removed


def down(experiment: str | None = None, client: docker.DockerClient | None = None,
         progress: Progress | None = None) -> Removed:
    """Remove every labelled container, network and volume (of one experiment, or all)."""
    return DockerRuntime(client or docker.from_env()).remove(experiment, progress)
