"""Removal by label: every site's teardown, and ``rune down``'s after a crash.

Everything the testbed makes carries its labels (:mod:`.labels`), so an experiment (or all of
them) can be removed with no state from the master that made it. On a swarm manager the
services go first (:meth:`~.swarm.services.Swarm.remove_services`: their tasks end on every
node, and the overlays are free once they have); then the engine's containers, networks and
volumes (:meth:`~.containers.DockerRuntime.remove`, in the order that gives the engine least to
get wrong).
"""

from __future__ import annotations

from rune_master.defaults import TIMEOUTS, Timeouts
from rune_master.site.containers import Runtime
from rune_master.site.resources import Progress, Removed


def remove_by_label(runtime: Runtime, experiment: str | None = None,
                    progress: Progress | None = None, timeouts: Timeouts = TIMEOUTS) -> Removed:
    """Remove what is labelled with ``experiment`` (everything of ours without it)."""
    report = progress or (lambda what, done, total: None)
    services = Removed()
    if runtime.nodes()[2]:  # a swarm manager
        runtime.swarm(timeouts).remove_services(experiment, services, report)
    removed = runtime.remove(experiment, progress)
    removed.services = services.services
    removed.left = services.left + removed.left
    return removed
