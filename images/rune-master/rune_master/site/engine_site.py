"""One Docker engine: two bridge networks, a container per space, their namespaces from here.

Bring-up, in order: both networks on blocks of their own (:mod:`.subnets`); the master's space
endpoint bound to the management network's gateway; the plan of every space (:mod:`.bringup`)
and its compose file; the containers, a few at a time; then in every space's namespace the
CONDUIT table, and the shaper on every robot's experiment interface (:class:`.node.NodeWork`).
At the end the spaces stop one at a time (:class:`.node.NodeSpaces`), each one's logs are
copied out and its container removed as soon as it has stopped (:mod:`.logcopy`), and the last
run out puts back the host settings the shaper raised.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from channel.deltaq import DeltaQMatrix
from channel.shaper import Shaper, ShaperError, choose_backend, neighbours
from rune_master.site.base import SiteBase, SitePlan
from rune_master.site.bringup import (
    BringUp,
    compose_document,
    network_names,
    plan_spaces,
    write_compose,
)
from rune_master.site.containers import Runtime
from rune_master.site.logcopy import LogCopy
from rune_master.site.node import FreeWatch, NodeSpaces, NodeWork
from rune_master.site.resources import Leftover, container_name
from rune_master.site.usage import SpacesUsage
from runespace.protocol import SpaceAddress


class EngineSite(SiteBase):
    """:class:`~.base.Site` on one engine (``runtime``); ``shaper_factory`` makes the shaper of
    the backend the kernel supports (or the plan names)."""

    def __init__(self, runtime: Runtime, shaper_factory: Callable[[str], Shaper]) -> None:
        super().__init__(runtime)
        self.shaper_factory = shaper_factory
        self._bringup: BringUp | None = None
        self._work: NodeWork | None = None  # the namespaces' side, once prepared
        self._usage: SpacesUsage | None = None  # the spaces' cgroup counters
        self._log_copy: LogCopy | None = None  # the spaces' logs, copied as they stop
        self._server: Any = None  # the space endpoint's listening server
        self._watch: FreeWatch | None = None  # the free-running spaces' exits, while stepping

    def _container(self, space: str) -> str:
        return container_name(self.plan.experiment_id, space)

    # -- bring-up ----------------------------------------------------------------------------
    async def bring_up(self, plan: SitePlan) -> dict[str, SpaceAddress]:
        self._plan = plan
        self._bringup = BringUp(self.runtime, plan.experiment_id)
        nets = network_names(plan.experiment_id)
        await asyncio.to_thread(self._bringup.networks, nets)
        gateway = await asyncio.to_thread(self.runtime.gateway, nets.management)
        self._server = await plan.serve_spaces(gateway, plan.space_port)
        url = f"http://{gateway}:{plan.space_port}"
        specs = await asyncio.to_thread(
            plan_spaces, plan.experiment, plan.experiment_id, plan.image_tag, nets, url,
            plan.tokens, profile=plan.profile, image_id=self.runtime.image_id)
        self.compose_file = await asyncio.to_thread(
            write_compose, compose_document(specs, nets, plan.experiment_id), plan.compose_dir,
            plan.experiment_id)
        directory = await asyncio.to_thread(self._bringup.spaces, specs, plan.progress,
                                            plan.check_stop, plan.bringup_concurrency)
        plan.check_stop()
        await asyncio.to_thread(self._prepare, directory, gateway)
        return directory

    def _prepare(self, directory: dict[str, SpaceAddress], gateway: str) -> None:
        """CONDUIT rules in every space's namespace, then the shaper on every robot's."""
        plan = self.plan
        everyone = directory
        self.backend = choose_backend(plan.shaper_backend)
        self._work = NodeWork(self.shaper_factory(self.backend), gateway)
        netns = {}
        for s in directory:
            try:
                netns[s] = self.runtime.netns(self._container(s))
            except RuntimeError:  # not running: a free-running program may already have
                if s not in plan.free:  # exited, which the watch records at step 0
                    raise
        directory = {s: a for s, a in directory.items() if s in netns}
        self._usage = SpacesUsage({s: pid for s, ns in netns.items()
                                   if (pid := getattr(ns, "pid", None))})
        self._work.prepare([plan.on_node(everyone, s, netns[s]) for s in directory],
                           plan.progress, gone=self._exited)
        if plan.capture is not None and plan.capture_spec is not None:
            self._work.open_taps(plan.capture, plan.capture_spec,
                                 [plan.on_node(everyone, s, netns[s])
                                  for s in plan.capture_spec.spaces if s in directory],
                                 plan.progress)

    @property
    def shaper(self) -> Shaper | None:
        """The shaper of the spaces' namespaces, once prepared (until the shaping closes)."""
        return self._work.shaper if self._work is not None else None

    def started(self) -> set[str]:
        return set(self._bringup.spaces_made) if self._bringup is not None else set()

    def _exited(self, space: str) -> bool:
        """A free-running space whose program has already ended (the watch reports it once
        the run steps)."""
        return space in self.plan.free and \
            self.runtime.exit_status(self._container(space)) is not None

    # -- stepping ----------------------------------------------------------------------------
    def begin(self) -> None:
        if self.plan.free:
            self._watch = FreeWatch(self.runtime, {s: self._container(s) for s in self.plan.free
                                                   if s in self.started()},
                                    self.plan.free_exited)
        if self._usage is not None:
            self._usage.start()

    async def shape(self, matrix: DeltaQMatrix, live: set[str]) -> int:
        if self._work is None:
            return 0
        # netlink sends block: kept off the loop that serves the barrier
        return await asyncio.to_thread(self._shape, matrix, live)

    def _shape(self, matrix: DeltaQMatrix, live: set[str]) -> int:
        assert self._work is not None
        watch = self._watch
        if watch is not None:
            live = live - watch.gone()
        try:
            return self._work.shape(matrix, live)
        except ShaperError:
            # a free-running space's program may have ended since the watch last looked (its
            # namespace went with it): then it is out, and the step shaped without it
            if watch is None or not watch.poll():
                raise
            return self._work.shape(matrix, live - watch.gone())

    async def control(self, op: str, space: str) -> None:
        await asyncio.to_thread(self.runtime.control, self._container(space), op)

    async def end(self, steps: int) -> None:
        if self._watch is not None:
            await asyncio.to_thread(self._watch.close)
        if self._usage is not None:
            await asyncio.to_thread(self._usage.stop, steps)

    # -- the end -----------------------------------------------------------------------------
    async def close_shaping(self) -> list[Leftover]:
        if self._work is None:
            return []
        work, self._work = self._work, None
        # the containers are removed next, and each namespace with its container
        problems = await asyncio.to_thread(work.close, True)
        return [Leftover("shaper state", work.shaper.name, p) for p in problems]

    def _node(self) -> NodeSpaces:
        """The spaces bring-up made, on this engine, in the definition's order."""
        started = self.started()
        names = [s for s in self.plan.experiment.definition.names if s in started]
        return NodeSpaces(self.runtime, {s: self._container(s) for s in names},
                          self.plan.robots, self.plan.timeouts, free=self.plan.free)

    async def stop_spaces(self, why: str) -> None:
        if self._plan is None:
            return
        plan = self.plan
        node = self._node()
        # each space's logs are copied out as soon as it has stopped, and its container
        # removed, while the next stops (the engine's removals off the end of the run)
        self._log_copy = LogCopy(plan.logs, node.archive, then=lambda space:
                                 self.runtime.remove_stopped(self._container(space)))
        try:
            await node.stop(lambda space: plan.barrier.stop_space(space, why),
                            waiting=plan.barrier.waiting,
                            network=network_names(plan.experiment_id).experiment,
                            stopped=self._log_copy.copy, progress=plan.progress)
        finally:
            if self._server is not None:  # the spaces are gone: nothing more connects
                self._server.close()

    async def collect_logs(self) -> dict[str, str]:
        if self._plan is None:
            return {}
        node = self._node()
        # the copy the stop started, or one of its own when the stop did not get that far
        copy, self._log_copy = self._log_copy, None
        if copy is None:
            copy = LogCopy(self.plan.logs, node.archive)
        await asyncio.to_thread(copy.finish, list(node.containers), self.plan.progress)
        return copy.missing

    async def teardown(self) -> list[Leftover]:
        if self._bringup is None or self._plan is None:
            return []
        left = await asyncio.to_thread(self._bringup.undo, self.plan.progress)
        if not left and not await asyncio.to_thread(self.runtime.in_use):
            # the last run out puts back the host settings the shaper raised (as rune down)
            for path, value in neighbours.restore().items():
                self.plan.publish({"event": "sysctl_restored", "path": path, "value": value})
        return left

    def report(self) -> dict[str, Any]:
        usage = self._usage.result if self._usage is not None else None
        return {"usage": usage} if usage is not None else {}
