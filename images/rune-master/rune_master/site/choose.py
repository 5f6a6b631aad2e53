"""Which site an experiment runs on: the one engine, unless its placement spans nodes."""

from __future__ import annotations

from collections.abc import Callable

from channel.shaper import Shaper
from rune_master.site.base import Site
from rune_master.site.containers import Runtime
from rune_master.site.engine_site import EngineSite
from rune_master.site.placement import Placement
from rune_master.site.swarm.site import SwarmSite


def site_for(runtime: Runtime, placement: Placement | None,
             shaper_factory: Callable[[str], Shaper]) -> Site:
    """A swarm site when ``placement`` puts spaces on other nodes than the master's, else the
    engine's own (each node's agent makes its own shaper, of its own kernel's backend)."""
    if placement is not None and placement.spans_nodes:
        return SwarmSite(runtime, placement)
    return EngineSite(runtime, shaper_factory)
