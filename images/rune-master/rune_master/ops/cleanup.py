"""Teardown by label: what ``rune down`` and ``make down`` do.

It needs no state from a master that may have died: everything the testbed made is found by its
labels (:mod:`rune_master.site.labels`), and removed as every site's teardown removes it
(:func:`rune_master.site.teardown.remove_by_label`: a swarm's services first).
Removing everything ends every run, so the host settings the shaper raised for them are put back
too (``channel.shaper.neighbours``); what is left after that, ``rune_master.ops.verify`` finds.
"""

from __future__ import annotations

import contextlib

import docker

from channel.netns import LocalNetns, NetnsError
from channel.shaper import medium, neighbours
from rune_master.site import conduits
from rune_master.site.containers import DockerRuntime
from rune_master.site.resources import Progress, Removed
from rune_master.site.teardown import remove_by_label


def down(experiment: str | None = None, client: docker.DockerClient | None = None,
         progress: Progress | None = None) -> tuple[Removed, dict[str, int]]:
    """Remove every labelled container, network and volume (of one experiment, or all); with
    all of them gone, the raised host sysctls are put back (returned: path → value)."""
    removed = remove_by_label(DockerRuntime(client or docker.from_env()), experiment, progress)
    # the per-receiver medium's tables and the forwarding robots' guards are on the host, not
    # in a container: those whose bridge or port went with the networks and containers (all
    # of them, when everything is removed)
    with contextlib.suppress(OSError, NetnsError):  # verify reports what is left
        host = LocalNetns.own(timeout_s=10)
        medium.remove_orphan_tables(host, every=experiment is None)
        conduits.remove_orphan_guards(host, every=experiment is None)
    # a network only the engine's miscount holds runs nothing: the settings may go back
    ended = experiment is None and all(x.engine_miscount for x in removed.left)
    restored = neighbours.restore() if ended else {}
    return removed, restored
