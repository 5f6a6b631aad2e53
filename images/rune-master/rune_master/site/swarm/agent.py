"""``rune agent``: one node's part of an experiment that spans several nodes.

The master deploys it as a global service (:mod:`rune_master.site.swarm.services`), one task
per node, on the node's host network, with the host's ``/proc`` (the spaces' namespaces) and
the node's engine socket. It holds one WebSocket to the master
(:mod:`rune_master.site.swarm.wire`) and:

* loads the images its node lacks, streamed from the master (no registry needed);
* serves its node's spaces their configuration and the barrier, on the node's address (the same
  endpoint as the master's own, :mod:`rune_master.step.space_endpoint`), relaying: one message to
  the master when its spaces have all arrived, one from it with every space's release;
* does what is done inside its spaces' namespaces (:class:`~rune_master.site.node.NodeWork`):
  CONDUIT tables, the shaper (either backend, probed on this node), each step's changed pairs;
* does to its spaces' containers what the one engine does to its own, with the same code
  (:class:`~rune_master.site.node.NodeSpaces` on the node's engine): a fault's kill, pause or
  thaw, the stop one at a time, the log archives it sends when the run is over; and undoes the
  shaper's state.

When the master goes away, so does the agent: its spaces cannot step without it.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import docker
import docker.errors
from docker.models.containers import Container
from websockets.asyncio.client import ClientConnection, connect

from channel.capture.capture import Capture, Reader
from channel.netns import LocalNetns, interface_ipv4
from channel.shaper import BACKENDS, choose_backend, probe_backend
from channel.shaper.medium import MediumShaper
from channel.shaper.span import RemoteRobot, Span, interface_mac, overlay_netns
from rune_master.site.containers import DockerRuntime
from rune_master.site.labels import selector
from rune_master.site.node import NodeSpaces, NodeWork, SpaceOnNode
from rune_master.site.resources import ignore_gone
from rune_master.site.swarm import wire
from rune_master.site.swarm.services import HOST_PROC, NODE_SOCKET, TASK_ENV, TASK_LABEL
from rune_master.step.barrier import Frame, Reply
from rune_master.step.space_endpoint import SpaceEndpoint
from rune_master.tokens import matches
from runespace.protocol import Report, SpaceConfig, Stop, decode_to_space
from runespace.scenario import Capture as CaptureSpec

#: A space that has not arrived this long after the first of its node's spaces is left to
#: the master's timeout: the others are sent on without it.
PARTIAL_AFTER_S = 1.0
CAPTURE_FORWARD_S = 0.05  # how often a node's captured packets go to the master, at most


class RelayBarrier:
    """The barrier as a node's spaces see it (``StepBarrier``'s face to the space endpoint):
    arrivals go to the master in one message per step, its releases come back to each space."""

    def __init__(self, spaces: set[str], send: Callable[[str], None]) -> None:
        self.live = set(spaces)
        self.send = send
        self._arrived: dict[int, dict[str, Report | None]] = {}
        self._waiting: dict[str, Reply] = {}
        self._timers: dict[int, asyncio.TimerHandle] = {}
        self._stopped: Frame | None = None

    def arrive_nowait(self, space: str, step: int, report: Report | None, reply: Reply) -> None:
        if self._stopped is not None:
            reply(self._stopped)
            return
        if space not in self.live:
            reply(Frame.of(Stop(reason=f"space {space} is out of the run")))
            return
        pending = self._arrived.setdefault(step, {})
        pending[space] = report
        self._waiting[space] = reply
        if self.live <= pending.keys():
            self._flush(step)
        elif step not in self._timers:
            loop = asyncio.get_running_loop()
            self._timers[step] = loop.call_later(PARTIAL_AFTER_S, self._flush, step)

    def disconnect(self, space: str, why: str = "connection closed") -> None:
        if space in self.live:
            self.live.discard(space)
            self._waiting.pop(space, None)
            self.send(wire.text("gone", space=space, why=why))
            for step, pending in list(self._arrived.items()):
                if self.live <= pending.keys():
                    self._flush(step)

    def _flush(self, step: int) -> None:
        timer = self._timers.pop(step, None)
        if timer is not None:
            timer.cancel()
        batch = self._arrived.pop(step, {})
        if batch:
            reports = {s: r.model_dump_json() for s, r in batch.items() if r is not None}
            self.send(wire.text("arrived", step=step, spaces=list(batch), reports=reports))

    def stop_space(self, space: str, reason: str) -> bool:
        """Its Stop now, if it waits; True then."""
        reply = self._waiting.pop(space, None)
        self.live.discard(space)
        if reply is None:
            return False
        reply(Frame.of(Stop(reason=reason)))
        return True

    def release(self, spaces: list[str], everyone: str, special: dict[str, str]) -> None:
        """The master's frames: ``special`` for some spaces, ``everyone`` for the rest."""
        frames: dict[str, Frame] = {}
        for space in spaces:
            data = special.get(space, everyone)
            frame = frames.get(data)
            if frame is None:
                frame = frames[data] = Frame(decode_to_space(data), data.encode())
            if frame.stop:
                self._stopped = self._stopped or frame
            reply = self._waiting.pop(space, None)
            if reply is not None:
                reply(frame)
        if self._stopped is not None:  # the run is over: everyone still waiting is told
            for reply in self._waiting.values():
                reply(self._stopped)
            self._waiting.clear()


@dataclass
class LocalSpace:
    """One of this node's spaces, as the master described it in ``prepare``."""

    name: str
    container: str
    token: str
    config: SpaceConfig


class NodeRun:
    """This node's share of the run, as the space endpoint asks it (``ExperimentRun``'s face)."""

    def __init__(self) -> None:
        self.ready = asyncio.Event()
        self.barrier: RelayBarrier | None = None
        self.spaces: dict[str, LocalSpace] = {}

    def config_for(self, space: str) -> SpaceConfig:
        return self.spaces[space].config

    def space_of_token(self, token: str) -> tuple[NodeRun, str] | None:
        for s in self.spaces.values():
            if matches(token, s.token):  # constant-time, as the master's own endpoint
                return self, s.name
        return None


class Agent:
    """One connection to the master, and what it asks of this node."""

    def __init__(self, ws: ClientConnection, node: str, engine: docker.DockerClient,
                 master: str) -> None:
        self.ws = ws
        self.node = node
        self.master = master  # the master's address, as this node reaches it
        self.engine = engine
        self.runtime = DockerRuntime(engine)  # the one engine's own calls, on this node's
        self.run = NodeRun()
        self.work: NodeWork | None = None
        self.span: Span | None = None  # the medium's tunnels to and from the other nodes
        self.node_spaces: NodeSpaces | None = None
        self.matrix: wire.NodeMatrix | None = None
        self.server: asyncio.AbstractServer | None = None
        self._sends: set[asyncio.Task] = set()
        self._image: tuple[str, Path] | None = None  # (tag, file) of the image being received
        # this node's share of the run's capture: its robots' taps, forwarded as they come
        self.capture: Capture | None = None
        self._capture_reader: Reader | None = None
        self._forward: asyncio.Task | None = None

    def send(self, message: str | bytes) -> None:
        """Queue a message from a callback (the relay); order is kept by the connection."""
        task = asyncio.get_running_loop().create_task(self.ws.send(message))
        self._sends.add(task)
        task.add_done_callback(self._sends.discard)

    async def hello(self) -> None:
        images = {}
        for image in self.engine.images.list():
            for tag in image.tags:
                images[tag] = image.id
        await self.ws.send(wire.text("hello", node=self.node, mtu=underlay_mtu(self.master),
                                     backend=probe_backend(), images=images))

    async def serve(self) -> None:
        async for message in self.ws:
            header, payload = wire.decode(message)
            kind = header["type"]
            try:
                await self.handle(kind, header, payload)
            except Exception as e:
                await self.ws.send(wire.text("error", about=kind,
                                             why=f"{type(e).__name__}: {e}"))

    async def handle(self, kind: str, header: dict, payload: bytes) -> None:
        if kind == "welcome":
            endpoint = SpaceEndpoint(self.run.space_of_token)
            self.server = await endpoint.serve(header["address"], header["port"])
            need = [tag for tag, image_id in header["images"].items()
                    if not self._has_image(tag, image_id)]
            await self.ws.send(wire.text("listening", need=need))
        elif kind == "image":
            await self.ws.send(await asyncio.to_thread(self._receive_image, header, payload))
        elif kind == "prepare":
            t0 = time.perf_counter()
            backend, macs = await asyncio.to_thread(self._prepare, header)
            if self._capture_reader is not None:
                self._forward = asyncio.get_running_loop().create_task(
                    self._forward_capture(self._capture_reader))
            self.run.ready.set()
            await self.ws.send(wire.text("prepared", backend=backend, macs=macs,
                                         ms=round((time.perf_counter() - t0) * 1e3, 1)))
        elif kind == "span":
            t0 = time.perf_counter()
            stand_ins = await asyncio.to_thread(self._span, header)
            await self.ws.send(wire.text("spanned", stand_ins=stand_ins,
                                         ms=round((time.perf_counter() - t0) * 1e3, 1)))
        elif kind == "shape":
            t0 = time.perf_counter()
            changed = await asyncio.to_thread(self._shape, header, payload)
            await self.ws.send(wire.text("shaped", step=header["step"], changed=changed,
                                         ms=round((time.perf_counter() - t0) * 1e3, 3)))
        elif kind == "stamp":
            if self.capture is not None:
                self.capture.stamp(header["step"], header["t"])
        elif kind == "capture_close":
            await self._close_capture()
            await self.ws.send(wire.text("capture_closed"))
        elif kind == "release":
            assert self.run.barrier is not None
            self.run.barrier.release(header["spaces"], header["everyone"], header["special"])
        elif kind == "control":  # a fault: kill, pause or thaw one of this node's spaces
            assert self.node_spaces is not None
            await asyncio.to_thread(self.node_spaces.control, header["op"], header["space"])
            await self.ws.send(wire.text("controlled", space=header["space"], op=header["op"]))
        elif kind == "stop_spaces":
            await self._stop_spaces(header["reason"])
            await self.ws.send(wire.text("spaces_stopped"))
        elif kind == "collect_logs":
            for name, data, why in await asyncio.to_thread(self._archives):
                if data is None:
                    await self.ws.send(wire.text("no_logs", space=name, why=why))
                else:
                    await self.ws.send(wire.binary("logs", data, space=name))
            await self.ws.send(wire.text("logs_done"))
        elif kind == "close":
            # the run's end: the services and their containers go next, their namespaces too
            await self._close_capture()
            problems = await asyncio.to_thread(self.close_work, True)
            await self.ws.send(wire.text("closed", problems=problems))
        elif kind == "leave":
            # the last word: the node's engine removes the run's containers on this node, this
            # agent's last (and so the agent), and the node reports its task ended only then;
            # a removed service's task containers would go on their own, seconds after the
            # run had returned
            own = await asyncio.to_thread(self._remove_containers)
            await self.ws.send(wire.text("leaving"))
            if own is not None:  # the engine goes on once it has killed us
                with contextlib.suppress(docker.errors.APIError, OSError):
                    await asyncio.to_thread(own.remove, force=True)

    # -- the node's side of each request -----------------------------------------------------
    def _remove_containers(self) -> Container | None:
        """The experiment's containers on this node, but the agent's own, which it returns
        (none when the agent is not a swarm task: a test runs it on its own)."""
        experiment, task = os.environ.get("RUNE_EXPERIMENT"), os.environ.get(TASK_ENV)
        if not experiment or not task:
            return None
        own = None
        for container in self.engine.containers.list(all=True, ignore_removed=True,
                                                     filters=selector(experiment)):
            if container.labels.get(TASK_LABEL) == task:
                own = container
            else:
                ignore_gone(lambda c=container: c.remove(force=True))
        return own

    async def _stop_spaces(self, reason: str) -> None:
        """This node's spaces, one at a time, as the master does on one engine."""
        barrier = self.run.barrier
        if barrier is None or self.node_spaces is None:
            return
        await self.node_spaces.stop(lambda space: barrier.stop_space(space, reason))

    def _has_image(self, tag: str, image_id: str) -> bool:
        try:
            return self.engine.images.get(tag).id == image_id
        except docker.errors.ImageNotFound:
            return False

    def _receive_image(self, header: dict, payload: bytes) -> str:
        """A chunk of ``docker save``; the last one loads the whole into the node's engine."""
        tag = header["tag"]
        if self._image is None or self._image[0] != tag:
            self._image = (tag, Path(tempfile.mkstemp(prefix="rune-image-")[1]))
        path = self._image[1]
        with path.open("ab") as f:
            f.write(payload)
        if not header["last"]:
            return wire.text("image_chunk", tag=tag)
        try:
            with path.open("rb") as f:
                self.engine.images.load(f)
        finally:
            path.unlink(missing_ok=True)
            self._image = None
        return wire.text("image_loaded", tag=tag)

    def _prepare(self, header: dict) -> tuple[str, dict[str, str]]:
        """This node's spaces prepared; the backend, and (with ``span``) each robot's MAC."""
        spaces = header["spaces"]
        self._check_engine(spaces)
        self.run.spaces = {s["name"]: LocalSpace(s["name"], s["container"], s["token"],
                                                 SpaceConfig.model_validate(s["config"]))
                           for s in spaces}
        self.run.barrier = RelayBarrier(set(self.run.spaces), self.send)
        backend = choose_backend(header["backend"])
        on_node = [SpaceOnNode.from_wire(s, LocalNetns(f"{HOST_PROC}/{s['pid']}/ns/net",
                                                       pid=s["pid"]))
                   for s in spaces]
        robots = [s for s in on_node if s.experiment_ip]
        span = header.get("span")
        shaper, bridges = BACKENDS.create(backend), None
        if span:  # the medium on this node's overlay bridges (docs/manet.md)
            shaper = MediumShaper(bridge_netns=self._overlay(span["experiment"], robots[0],
                                                             robots[0].experiment_ip)) \
                if robots else MediumShaper()  # no robot here: nothing to shape on this node
            routers = [s for s in on_node if s.forwarding]
            if routers:  # where their CONDUIT guards go
                bridges = self._overlay(span["management"], routers[0],
                                        routers[0].management_ip)
        self.work = NodeWork(shaper, header["barrier_ip"], host=bridges)
        self.matrix = wire.NodeMatrix(tuple(header["robots"]))
        self.node_spaces = NodeSpaces(self.runtime, {s["name"]: s["container"] for s in spaces},
                                      [s.name for s in robots])
        self.work.prepare(on_node)
        if header.get("capture"):
            self._open_capture(header["capture"], on_node)
        macs = {s.name: interface_mac(s.netns, s.netns.interface_with(s.experiment_ip))
                for s in robots if s.name in self.work.attached} if span else {}
        return backend, macs

    def _overlay(self, network: str, space: SpaceOnNode, ip: str | None) -> LocalNetns:
        """The engine's namespace of this node's bridge of overlay ``network``: the one the
        interface of ``space`` with address ``ip`` leads to (``channel.shaper.span``)."""
        assert ip is not None
        network_id = self.engine.networks.get(network).id
        # the engine's mount table, as the space's shim (its parent, in the engine's mount
        # namespace) sees it: the agent's own container has none of the engine's bind mounts
        status = Path(f"{HOST_PROC}/{space.netns.pid}/status").read_text()
        shim = next(line.split()[1] for line in status.splitlines()
                    if line.startswith("PPid:"))
        return overlay_netns(network_id, space.netns, space.netns.interface_with(ip),
                             proc=HOST_PROC, pid=int(shim))

    def _span(self, header: dict) -> int:
        """The receivers of this node's robots and the stand-ins of the others'
        (``channel.shaper.span``); how many stand-ins."""
        assert self.work is not None
        here = self.work.attached
        local = {name: vni for name, vni, _, _ in header["robots"] if name in here}
        remote = [RemoteRobot(name, vni, address, mac)
                  for name, vni, address, mac in header["robots"] if name not in self.run.spaces]
        if not local:  # no robot of ours sends or receives on the medium
            return 0
        assert isinstance(self.work.shaper, MediumShaper)
        self.span = Span(self.work.shaper, LocalNetns.own(), header["address"], header["mtu"])
        self.span.open(local, remote)
        return len(remote)

    def close_work(self, namespaces_going: bool = False) -> list[str]:
        """The shaper's state undone, then the medium's tunnels; what could not be, a line
        each."""
        problems = self.work.close(namespaces_going) if self.work is not None else []
        self.work = None
        if self.span is not None:
            problems += self.span.close()
            self.span = None
        return problems

    def _open_capture(self, wanted: dict, spaces: list[SpaceOnNode]) -> None:
        """The taps of this node's robots that the run captures; no file here: the blocks go
        to the master as they come (``_forward_capture``)."""
        spec = CaptureSpec(tuple(wanted["spaces"]), tuple(wanted["taps"]), wanted["snaplen"])
        mine = [s for s in spaces if s.name in spec.spaces and s.experiment_ip]
        if not mine or self.work is None:
            return
        self.capture = Capture(None, spec.snaplen)
        # before any tap, and never let go: the master's file is this node's only copy
        self._capture_reader = self.capture.subscribe(backlog=0)
        self.work.open_taps(self.capture, spec, mine)

    async def _forward_capture(self, reader: Reader) -> None:
        """This node's live capture to the master, a batch every CAPTURE_FORWARD_S."""
        while True:
            blocks = reader.take()
            if blocks is None:
                return
            if blocks:
                await self.ws.send(wire.binary("captured", blocks))
            else:
                await asyncio.sleep(CAPTURE_FORWARD_S)

    async def _close_capture(self) -> None:
        """The taps closed and every packet they took sent on."""
        capture, self.capture, self._capture_reader = self.capture, None, None
        if capture is not None:
            await asyncio.to_thread(capture.close)
        forward, self._forward = self._forward, None
        if forward is not None:
            await forward  # it ends once the closed capture's reader is drained

    def _shape(self, header: dict, payload: bytes) -> int:
        assert self.work is not None and self.matrix is not None
        matrix = self.matrix.update(payload)
        return self.work.shape(matrix, set(header["live"]))

    def _archives(self) -> list[tuple[str, bytes | None, str]]:
        """(space, its log archive or None, why none) for each of this node's spaces."""
        out: list[tuple[str, bytes | None, str]] = []
        for s in self.run.spaces.values():
            try:
                data = self.node_spaces.archive(s.name) if self.node_spaces else None
            except docker.errors.APIError as e:
                out.append((s.name, None, f"{self.socket}: {e.explanation or e}"))
                continue
            out.append((s.name, data, "" if data is not None
                        else f"no container {s.container[:12]} on {self.socket}"))
        return out

    @property
    def socket(self) -> str:
        """The engine this agent works with, as the node knows it (for errors)."""
        return f"the engine at {os.environ.get('RUNE_NODE_SOCKET', NODE_SOCKET)}"

    def _check_engine(self, spaces: list[dict]) -> None:
        """Each space is a container of the engine this agent reaches, with the pid the master
        found: else the agent works on another node's engine (its socket bound from the wrong
        path), shapes namespaces that are not its spaces', and finds no log at the end."""
        wrong = []
        for s in spaces:
            try:
                pid = self.engine.containers.get(s["container"]).attrs["State"]["Pid"]
            except docker.errors.NotFound:
                pid = None
            if pid != s["pid"]:
                wrong.append(s["name"])
        if wrong:
            raise RuntimeError(
                f"{self.socket} has no container of {', '.join(wrong)}, which the swarm runs on "
                f"node {self.node}: the agent reaches another engine than its node's (set "
                "RUNE_NODE_SOCKET on the master to the nodes' engine socket)")


def underlay_mtu(toward: str) -> int:
    """The MTU of the interface this node reaches ``toward`` (the master) by."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect((toward, 9))
        ip = probe.getsockname()[0]
        for _, name in socket.if_nameindex():
            if interface_ipv4(probe, name) == ip:
                return int(Path(f"/sys/class/net/{name}/mtu").read_text())
    except OSError:
        pass
    finally:
        probe.close()
    return 1500


async def run_agent(url: str, token: str, node: str, engine: docker.DockerClient) -> int:
    headers = {"Authorization": f"Bearer {token}"}
    async with connect(url, additional_headers=headers, max_size=wire.MAX_MESSAGE,
                       ping_interval=2, ping_timeout=10) as ws:
        agent = Agent(ws, node, engine, urlparse(url).hostname or "")
        await agent.hello()
        try:
            await agent.serve()
        finally:
            # the master is gone: leave the namespaces as found
            await asyncio.to_thread(agent.close_work)
            if agent.server is not None:
                agent.server.close()
    return 0


def main() -> int:
    """The agent's entry point (``rune agent``), configured by the service's environment."""
    try:
        url, token = os.environ["RUNE_MASTER_AGENT_URL"], os.environ["RUNE_AGENT_TOKEN"]
        node = os.environ["RUNE_NODE"]
    except KeyError as missing:
        print(f"rune agent: {missing} is not set; the master deploys the agent with it",
              file=sys.stderr)
        return 2
    engine = docker.DockerClient(base_url=f"unix://{NODE_SOCKET}")
    return asyncio.run(run_agent(url, token, node, engine))
