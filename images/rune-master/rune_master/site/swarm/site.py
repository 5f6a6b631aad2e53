"""A Docker Swarm: a service per space, pinned to its node, and an agent on every node.

Bring-up, in order (:mod:`.cluster` says what each part is): the agents' endpoint and their
global service; the images a node lacks, streamed to it; two attachable overlays with the
experiment's subnets; the stack file of the same services; a service per space; then every
node's agent prepares its node's spaces with the one engine's own code
(:mod:`rune_master.site.node`). Every step the master sends each agent its senders' changed
pairs; a fault goes to the node's agent; at the end each agent stops its node's spaces one at a
time and sends their logs.
"""

from __future__ import annotations

import asyncio
from typing import Any

from channel.deltaq import DeltaQMatrix
from channel.shaper import MEDIUM
from rune_master.site.base import SiteBase, SitePlan
from rune_master.site.bringup import BringUp, network_names, plan_spaces, write_compose
from rune_master.site.containers import Runtime
from rune_master.site.logcopy import LogCopy
from rune_master.site.placement import Placement
from rune_master.site.resources import Leftover
from rune_master.site.swarm.cluster import Cluster
from rune_master.site.swarm.services import stack_document
from rune_master.site.teardown import remove_by_label
from runespace.protocol import SpaceAddress


class SwarmSite(SiteBase):
    """:class:`~rune_master.site.base.Site` across the nodes of the swarm ``runtime``
    manages, as ``placement`` spreads the spaces."""

    def __init__(self, runtime: Runtime, placement: Placement) -> None:
        super().__init__(runtime)
        self.placement = placement
        self.cluster: Cluster | None = None
        self._made: list[str] = []  # the spaces whose services bring-up made

    async def bring_up(self, plan: SitePlan) -> dict[str, SpaceAddress]:
        self._plan = plan
        swarm = self.runtime.swarm(plan.timeouts)
        nodes, _, _ = await asyncio.to_thread(self.runtime.nodes)
        cluster = self.cluster = Cluster(swarm, plan.experiment_id, self.placement, nodes,
                                         plan.robots, plan.barrier, plan.publish,
                                         plan.timeouts)
        plan.publish({"event": "placement", "nodes": {
            n: self.placement.spaces_on(n) for n in self.placement.nodes}})
        agent_image = f"rune-master:{plan.image_tag}"
        await cluster.start_agents(agent_image, plan.node_socket)
        plan.check_stop()
        nets = network_names(plan.experiment_id)
        specs = plan_spaces(plan.experiment, plan.experiment_id, plan.image_tag, nets,
                            cluster.space_url, plan.tokens, profile=plan.profile)
        images = await asyncio.to_thread(
            lambda: {i: swarm.client.images.get(i).id for i in {s.image for s in specs}})
        await cluster.welcome(images, plan.progress)
        mtu = cluster.mtu
        overlays: dict[str, tuple[str, object, bool]] = {}

        def overlay(experiment: str, name: str, role: str, subnet) -> str:
            overlays[name] = (role, subnet, role == "experiment")
            return swarm.create_overlay(experiment, name, role, subnet, mtu,
                                        internal=role == "experiment")

        await asyncio.to_thread(BringUp(self.runtime, plan.experiment_id).networks, nets,
                                overlay)
        self.compose_file = await asyncio.to_thread(
            write_compose, stack_document(specs, self.placement.of, overlays, mtu, agent_image,
                                          plan.node_socket, plan.experiment_id),
            plan.compose_dir, plan.experiment_id, "stack.yml")
        plan.check_stop()
        self._made += [s.space for s in specs]
        directory = await cluster.run_spaces(specs, plan.progress)
        plan.check_stop()
        spaces = {space: {**plan.on_node(directory, space, None).wire(),
                          "token": plan.tokens[space],
                          "config": plan.config(space, directory).model_dump(mode="json")}
                  for space in directory}
        # the medium: on each node's bridge of the experiment overlay, joined across the nodes
        self.backend = await cluster.prepare(
            spaces, plan.shaper_backend, plan.capture, plan.capture_spec,
            span=nets if plan.shaper_backend == MEDIUM else None)
        return directory

    def stamp(self, step: int, t: float) -> None:
        if self.cluster is not None:
            self.cluster.stamp(step, t)

    async def close_capture(self) -> None:
        if self.cluster is not None:
            await self.cluster.close_capture()

    def started(self) -> set[str]:
        return set(self._made)

    def begin(self) -> None:
        """Nothing: each node's spaces' counters are not read across a swarm (yet)."""

    async def shape(self, matrix: DeltaQMatrix, live: set[str]) -> int:
        return await self.cluster.shape(matrix, live) if self.cluster is not None else 0

    async def control(self, op: str, space: str) -> None:
        assert self.cluster is not None
        await self.cluster.control(op, space)

    async def end(self, steps: int) -> None:
        return None

    async def close_shaping(self) -> list[Leftover]:
        if self.cluster is None:
            return []
        name = self.backend or "shaper"
        return [Leftover("shaper state", name, p) for p in await self.cluster.close()]

    async def stop_spaces(self, why: str) -> None:
        if self.cluster is not None:
            await self.cluster.stop_spaces(why)

    async def collect_logs(self) -> dict[str, str]:
        if self._plan is None:
            return {}
        archives, missing = ({}, {}) if self.cluster is None else \
            await self.cluster.collect_logs()
        started = self.started()
        names = [s for s in self._plan.experiment.definition.names if s in started]
        copy = LogCopy(self._plan.logs, archives.get, known=missing)
        await asyncio.to_thread(copy.finish, names, self._plan.progress)
        return copy.missing

    async def teardown(self) -> list[Leftover]:
        if self._plan is None:
            return []
        left: list[Leftover] = []
        if self.cluster is not None:
            left += [Leftover("container", f"{node}: the agent's",
                              "its node did not report its task ended")
                     for node in await self.cluster.leave()]
            self.cluster.disconnect()  # the end: every agent's connection closes, not a loss
        removed = await asyncio.to_thread(remove_by_label, self.runtime,
                                          self._plan.experiment_id, self._plan.progress,
                                          self._plan.timeouts)
        return left + removed.left

    def report(self) -> dict[str, Any]:
        return {"nodes_lost": dict(self.cluster.lost) if self.cluster is not None else {},
                "agents": self.cluster.report() if self.cluster is not None else None}
