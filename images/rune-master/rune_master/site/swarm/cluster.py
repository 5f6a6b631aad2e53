"""An experiment across a Docker Swarm: its services, its agents, and the master's side of them.

:class:`ExperimentRun` hands its bring-up, its per-step shaping, its logs and its teardown of
the shaper to a :class:`Cluster` when the placement spans nodes. In order:

1. the agents' endpoint, on the master's address as the nodes reach it; the agent service
   (one task per node); every node that holds spaces says hello (its MTU, its kernel's shaper
   backend, the images it has);
2. the images a node lacks, streamed from the master's engine (``docker save``) to its agent;
3. two overlays with the experiment's subnets, MTU the underlay's less VXLAN's;
4. one service per space, pinned to its node, told to reach the barrier at its node's agent;
5. once every task runs: each space's addresses, container and pid; each agent prepares its
   node's spaces (CONDUIT tables, shaper).

Each step the master quantises the whole ΔQ matrix once, and sends each agent only the pairs of
its node's senders whose quantised ΔQ changed; the step is released when every agent has
applied its part. The barrier is relayed: an agent sends one message when its node's spaces
have arrived, and gets one back with every release (:class:`AgentLink`).
"""

from __future__ import annotations

import asyncio
import contextlib
import secrets
import socket
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from channel.capture import pcapng
from channel.capture.capture import Capture
from channel.deltaq import DeltaQMatrix
from channel.shaper import ShaperError
from channel.shaper.changes import LinkChanges
from channel.shaper.neighbours import NeighbourTable
from channel.shaper.span import span_vni
from rune_master.defaults import AGENT_PORT, SPACE_PORT, TIMEOUTS, Timeouts
from rune_master.site.bringup import Networks
from rune_master.site.placement import Node, Placement
from rune_master.site.swarm import wire
from rune_master.site.swarm.services import VXLAN_OVERHEAD, Swarm, Task, service_name
from rune_master.step.barrier import Frame, StepBarrier
from rune_master.tokens import bearer_token, matches
from runespace.protocol import SpaceAddress, WorldReport
from runespace.scenario import Capture as CaptureSpec

if TYPE_CHECKING:
    from rune_master.site.resources import SpaceSpec



class AgentLink:
    """One node's agent: its requests and replies, and its share of the barrier."""

    def __init__(self, node: str, ws: ServerConnection, hello: dict) -> None:
        self.node = node
        self.ws = ws
        self.hello = hello
        self.barrier: StepBarrier | None = None
        self.on_gone: Callable[[str, str], None] = lambda node, why: None
        self.on_captured: Callable[[str, bytes], None] = lambda node, payload: None
        self._inbox: asyncio.Queue[tuple[dict, bytes]] = asyncio.Queue()
        self._frames: dict[str, Frame] = {}
        self._flush_due = False
        self._sends: set[asyncio.Task] = set()
        self.closed = asyncio.Event()

    # -- requests ----------------------------------------------------------------------------
    def send(self, message: str | bytes) -> None:
        task = asyncio.get_running_loop().create_task(self._send(message))
        self._sends.add(task)
        task.add_done_callback(self._sends.discard)

    def send_close(self) -> None:
        task = asyncio.get_running_loop().create_task(self.ws.close())
        self._sends.add(task)
        task.add_done_callback(self._sends.discard)

    async def _send(self, message: str | bytes) -> None:
        with contextlib.suppress(Exception):  # a lost agent is noticed by its reader
            await self.ws.send(message)

    async def expect(self, kind: str | tuple[str, ...],
                     timeout_s: float) -> tuple[dict, bytes]:
        """The next reply of ``kind`` (or of any of them); an ``error`` reply or a lost agent
        raises."""
        kinds = (kind,) if isinstance(kind, str) else kind
        while True:
            try:
                header, payload = await asyncio.wait_for(self._inbox.get(), timeout_s)
            except TimeoutError:
                raise TimeoutError(f"node {self.node}: no {kind!r} from its agent within "
                                   f"{timeout_s:g} s") from None
            if header["type"] == "error":
                raise RuntimeError(f"node {self.node}: {header['about']}: {header['why']}")
            if header["type"] == "lost":
                raise ConnectionError(f"node {self.node}: its agent is gone ({header['why']})")
            if header["type"] in kinds:
                return header, payload

    # -- the reader --------------------------------------------------------------------------
    async def read(self) -> None:
        why = "connection closed"
        try:
            async for message in self.ws:
                header, payload = wire.decode(message)
                if header["type"] == "arrived":
                    self._arrived(header)
                elif header["type"] == "gone":
                    if self.barrier is not None:
                        self.barrier.disconnect(header["space"], header["why"])
                elif header["type"] == "captured":
                    self.on_captured(self.node, payload)
                else:
                    self._inbox.put_nowait((header, payload))
        except Exception as e:
            why = f"{type(e).__name__}: {e}"
        finally:
            self.closed.set()
            self._inbox.put_nowait(({"type": "lost", "why": why}, b""))
            self.on_gone(self.node, why)

    # -- the barrier, relayed ----------------------------------------------------------------
    def _arrived(self, header: dict) -> None:
        assert self.barrier is not None
        reports = header["reports"]
        for space in header["spaces"]:
            raw = reports.get(space)
            report = WorldReport.model_validate_json(raw) if raw is not None else None
            self.barrier.arrive_nowait(space, header["step"], report,
                                       lambda frame, space=space: self._queue(space, frame))

    def _queue(self, space: str, frame: Frame) -> None:
        """A space's release; all of this node's go out in one message, once the barrier has
        answered every space it answers now (the flush runs after the release loop)."""
        self._frames[space] = frame
        if not self._flush_due:
            self._flush_due = True
            asyncio.get_running_loop().call_soon(self._flush)

    def _flush(self) -> None:
        self._flush_due = False
        frames, self._frames = self._frames, {}
        if not frames:
            return
        counts: dict[bytes, int] = {}
        for f in frames.values():
            counts[f.data] = counts.get(f.data, 0) + 1
        everyone = max(counts, key=counts.__getitem__)
        special = {s: f.data.decode() for s, f in frames.items() if f.data != everyone}
        self.send(wire.text("release", spaces=list(frames), everyone=everyone.decode(),
                            special=special))


#: Keep-alive of each agent's connection: a node that stops answering for this long (and one
#: second to close) is lost, well inside the barrier's timeout, so that its spaces fail as
#: the node's, at that step.
PING_INTERVAL_S = 1.0
PING_TIMEOUT_S = 4.0


class AgentsEndpoint:
    """Where the experiment's agents connect (``/v1/agents``, with the agent token)."""

    def __init__(self, token: str) -> None:
        self.token = token
        self.links: dict[str, AgentLink] = {}
        self._arrived = asyncio.Condition()
        self._server = None

    async def start(self, host: str, port: int) -> None:
        self._server = await serve(self._handler, host, port, process_request=self._check,
                                   max_size=wire.MAX_MESSAGE, ping_interval=PING_INTERVAL_S,
                                   ping_timeout=PING_TIMEOUT_S, close_timeout=1)

    def _check(self, connection: ServerConnection, request: Request) -> Response | None:
        given = bearer_token(request.headers.get("Authorization", ""))
        if request.path != wire.AGENTS_PATH or not matches(given, self.token):
            return Response(401, "Unauthorized", Headers(), b"unknown agent token\n")
        return None

    async def _handler(self, ws: ServerConnection) -> None:
        header, _ = wire.decode(await ws.recv())
        if header.get("type") != "hello":
            return
        link = AgentLink(header["node"], ws, header)
        async with self._arrived:
            self.links[link.node] = link
            self._arrived.notify_all()
        await link.read()

    async def wait_for(self, nodes: Sequence[str], timeout_s: float) -> dict[str, AgentLink]:
        async def all_there() -> None:
            async with self._arrived:
                await self._arrived.wait_for(lambda: set(nodes) <= set(self.links))

        try:
            await asyncio.wait_for(all_there(), timeout_s)
        except TimeoutError:
            missing = sorted(set(nodes) - set(self.links))
            raise TimeoutError(f"no agent on node(s) {', '.join(missing)} within "
                               f"{timeout_s:g} s (is rune-master:<version> on them?)") from None
        return {n: self.links[n] for n in nodes}

    def close(self) -> None:
        if self._server is not None:
            self._server.close()


def address_toward(addr: str) -> str:
    """This host's own address on the route to ``addr`` (where the nodes reach the master)."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect((addr, 9))
        return str(probe.getsockname()[0])
    finally:
        probe.close()


class Cluster:
    """The master's side of an experiment that spans the swarm's nodes."""

    def __init__(self, swarm: Swarm, experiment_id: str, placement: Placement,
                 nodes: Sequence[Node], robots: Sequence[str], barrier: StepBarrier,
                 publish: Callable[[dict], None], timeouts: Timeouts = TIMEOUTS) -> None:
        self.swarm = swarm
        self.timeouts = timeouts
        self.id = experiment_id
        self.placement = placement
        self.nodes = {n.hostname: n for n in nodes if n.hostname in placement.nodes}
        self.robots = tuple(robots)
        self.barrier = barrier
        self.publish = publish
        self.token = secrets.token_urlsafe(24)
        self.endpoint = AgentsEndpoint(self.token)
        self.links: dict[str, AgentLink] = {}
        self.agent_service = ""
        self.tasks: dict[str, Task] = {}
        self.lost: dict[str, str] = {}  # node → why it was lost
        self.apply_ms: list[float] = []  # the slowest agent's apply time, per step
        index = {r: i for i, r in enumerate(self.robots)}
        # each robot's node, by its index in the step's matrix (-1: none of the nodes')
        self._node_of = np.full(len(self.robots), -1, dtype=np.int64)
        self._number = {node: k for k, node in enumerate(self.nodes)}
        for node, k in self._number.items():
            self._node_of[[index[s] for s in placement.spaces_on(node) if s in index]] = k
        self._changes = LinkChanges()  # what every agent was last sent, over the links
        self._capture: Capture | None = None  # where the nodes' captured packets go
        self._capture_streams: dict[str, pcapng.StreamReader] = {}
        self._live: dict[str, list[str]] = {}  # the live robots each agent was last told of
        self._step = 0
        self._ending = False

    # -- bring-up ----------------------------------------------------------------------------
    async def start_agents(self, image: str, node_socket: str) -> str:
        """The agents' endpoint and service; returns the master's address as nodes see it."""
        toward = next(n.addr for n in self.nodes.values() if n.addr)
        master_ip = address_toward(toward)
        await self.endpoint.start(master_ip, AGENT_PORT)
        env = {"RUNE_MASTER_AGENT_URL": f"ws://{master_ip}:{AGENT_PORT}{wire.AGENTS_PATH}",
               "RUNE_AGENT_TOKEN": self.token, "RUNE_EXPERIMENT": self.id,
               "RUNE_NODE_SOCKET": node_socket}  # so that an agent's errors can name it
        self.agent_service = await asyncio.to_thread(self.swarm.deploy_agents, self.id, image,
                                                     env, node_socket)
        self.links = await self.endpoint.wait_for(sorted(self.nodes),
                                                  self.timeouts.swarm.agents_hello_s)
        for link in self.links.values():
            link.barrier = self.barrier
            link.on_gone = self._node_lost
        return master_ip

    @property
    def mtu(self) -> int:
        """The overlays' MTU: the smallest underlay's, less VXLAN's header."""
        return min(int(link.hello["mtu"]) for link in self.links.values()) - VXLAN_OVERHEAD

    async def welcome(self, images: dict[str, str], progress) -> None:
        """Each agent listens for its spaces; the images a node lacks are streamed to it."""
        for node, link in self.links.items():
            link.send(wire.text("welcome", address=self.nodes[node].addr, port=SPACE_PORT,
                                images=images))
        needs = {node: (await link.expect("listening", 60))[0]["need"]
                 for node, link in self.links.items()}
        todo = [(node, tag) for node, tags in needs.items() for tag in tags]
        for i, (node, tag) in enumerate(todo):
            await self._stream_image(self.links[node], tag)
            self.publish({"event": "image_sent", "node": node, "image": tag})
            progress("images", i + 1, len(todo))

    async def _stream_image(self, link: AgentLink, tag: str) -> None:
        chunks = await asyncio.to_thread(
            lambda: self.swarm.client.images.get(tag).save(chunk_size=wire.IMAGE_CHUNK,
                                                            named=tag))  # keep the tag
        iterator = iter(chunks)
        chunk = next(iterator, b"")
        while True:
            following = next(iterator, None)
            await link.ws.send(wire.binary("image", chunk, tag=tag, last=following is None))
            reply = "image_loaded" if following is None else "image_chunk"
            await link.expect(reply, 600)
            if following is None:
                return
            chunk = following

    def space_url(self, space: str) -> str:
        """Where a space reaches the barrier: its node's agent."""
        return f"http://{self.nodes[self.placement.of[space]].addr}:{SPACE_PORT}"

    async def run_spaces(self, specs: Sequence[SpaceSpec], progress) -> dict[str, SpaceAddress]:
        for i, spec in enumerate(specs):
            await asyncio.to_thread(self.swarm.run_space, spec, self.placement.of[spec.space])
            progress("services", i + 1, len(specs))
        names = {service_name(self.id, s.space): s for s in specs}
        self.tasks = {names[svc].space: task for svc, task in
                      (await asyncio.to_thread(self.swarm.wait_running, list(names))).items()}
        directory = {}
        for spec in specs:
            task = self.tasks[spec.space]
            directory[spec.space] = SpaceAddress(
                name=spec.space, kind=spec.kind, management_ip=task.addresses[spec.networks[0]],
                experiment_ip=(task.addresses.get(spec.networks[1])
                               if len(spec.networks) > 1 else None))
        return directory

    async def prepare(self, spaces: dict[str, dict], backend: str,
                      capture: Capture | None = None,
                      capture_spec: CaptureSpec | None = None,
                      span: Networks | None = None) -> str:
        """Each node's spaces (``spaces``: the per-space part of ``prepare``): CONDUIT tables,
        shaper, and the taps of the robots ``capture_spec`` names (their packets come back
        into ``capture``); returns the backend the nodes chose (one name, or several joined by
        ``+``). With ``span`` (the run's overlays) the shaper is the medium on each node's
        bridge of the experiment overlay, joined across the nodes (:meth:`span_medium`); a
        forwarding robot's guard is on its node's bridge of the management one."""
        wanted = None
        if capture is not None and capture_spec is not None:
            self._capture = capture
            wanted = {"spaces": list(capture_spec.spaces), "taps": list(capture_spec.taps),
                      "snaplen": capture_spec.snaplen}
            for link in self.links.values():
                link.on_captured = self._captured
        # The host's ARP table holds every pair of the run when the nodes share this host's
        # kernel (tests/multihost); on other machines each agent checks its own host's.
        with contextlib.suppress(OSError):
            n = len(self.robots)
            NeighbourTable().ensure(n * (n - 1))
        for node, link in self.links.items():
            mine = [{**spaces[s], "pid": self.tasks[s].pid,
                     "container": self.tasks[s].container_id}
                    for s in self.placement.spaces_on(node)]
            link.send(wire.text("prepare", spaces=mine, robots=list(self.robots),
                                backend=backend, barrier_ip=self.nodes[node].addr,
                                capture=wanted,
                                span=None if span is None else {
                                    "experiment": span.experiment,
                                    "management": span.management}))
        replies = await self._answers("prepared", 600)
        backends = set()
        macs: dict[str, str] = {}
        for link, (header, _) in zip(self.links.values(), replies, strict=True):
            backends.add(header["backend"])
            macs.update(header.get("macs", {}))
            self.publish({"event": "node_prepared", "node": link.node, "ms": header["ms"],
                          "backend": header["backend"]})
        if span is not None:
            await self.span_medium(macs)
        return "+".join(sorted(backends))

    async def span_medium(self, macs: dict[str, str]) -> None:
        """The medium joined across the nodes (``channel.shaper.span``): every agent is told
        every robot on the medium, its VNI, its node's address and its MAC; each makes the
        receivers of its own robots and the stand-ins of the others'."""
        node_of = {s: node for node in self.nodes for s in self.placement.spaces_on(node)}
        robots = [(r, span_vni(self.id, i), self.nodes[node_of[r]].addr, macs[r])
                  for i, r in enumerate(self.robots) if r in macs]
        for node, link in self.links.items():
            link.send(wire.text("span", robots=robots, address=self.nodes[node].addr,
                                mtu=self.mtu))
        for link, (header, _) in zip(self.links.values(), await self._answers("spanned", 600),
                                     strict=True):
            self.publish({"event": "node_spanned", "node": link.node, "ms": header["ms"],
                          "stand_ins": header["stand_ins"]})

    async def _answers(self, kind: str, timeout_s: float) -> list[tuple[dict, bytes]]:
        """Every agent's reply of ``kind``, in the links' order. Every node's answer is read
        before any failure is raised: an error left unread would be taken later for the
        answer to another request."""
        replies = await asyncio.gather(*(link.expect(kind, timeout_s)
                                         for link in self.links.values()),
                                       return_exceptions=True)
        failed = [r for r in replies if isinstance(r, BaseException)]
        if failed:
            raise type(failed[0])("; ".join(str(e) for e in failed))
        return replies  # type: ignore[return-value]

    # -- every step --------------------------------------------------------------------------
    async def shape(self, matrix: DeltaQMatrix, live: set[str]) -> int:
        """The step's ΔQ on every node; returns when every agent has applied its part.

        An agent is sent a step only when something of its node's changed: a pair of one of
        its senders (quantised), or which of its robots are live.
        """
        self._step += 1
        try:  # the pairs whose quantised ΔQ changed: over the links, not over n² (changes.py)
            flats, _ = self._changes.step(matrix)
        except ValueError as err:
            raise ShaperError(f"ΔQ matrix over {len(matrix.nodes)} nodes: {err}") from err
        senders, receivers = np.divmod(flats, len(matrix.nodes))
        owner = self._node_of[senders]
        waiting = []
        for node, link in self.links.items():
            mine = owner == self._number[node]
            i, j = senders[mine], receivers[mine]
            live_here = [r for r in self.placement.spaces_on(node) if r in live]
            if node in self.lost or (len(i) == 0 and live_here == self._live.get(node)):
                continue
            self._live[node] = live_here
            link.send(wire.binary("shape", wire.pack_changes(matrix, i, j),
                                  step=self._step, live=live_here))
            waiting.append(link)
        total, slowest = 0, 0.0
        for link in waiting:
            try:
                header, _ = await link.expect("shaped", self.timeouts.swarm.agent_shape_s)
            except (ConnectionError, TimeoutError) as e:  # the node is gone: not the run
                self._node_lost(link.node, str(e))
                continue
            except RuntimeError as e:  # the node's kernel refused: as on one host, the run
                raise ShaperError(str(e)) from e
            total += int(header["changed"])
            slowest = max(slowest, float(header["ms"]))
        self.apply_ms.append(slowest)
        return total

    # -- the capture (docs/capture.md): each node's agent taps its robots --------------------
    def _captured(self, node: str, payload: bytes) -> None:
        """A piece of a node's live capture (its own pcapng stream) into the run's."""
        if self._capture is None:
            return
        reader = self._capture_streams.setdefault(node, pcapng.StreamReader())
        try:
            self._capture.feed(reader.feed(payload))
        except ValueError as e:  # a node's stream that is not pcapng: that node's, not the run
            self.publish({"event": "error", "why": f"capture from node {node}: {e}"})

    def stamp(self, step: int, t: float) -> None:
        """The nodes' packets from now on carry step ``step``."""
        if self._capture is None:
            return
        for node, link in self.links.items():
            if node not in self.lost:
                link.send(wire.text("stamp", step=step, t=t))

    async def close_capture(self) -> None:
        """Every node's taps closed and their last packets in the run's capture."""
        if self._capture is None:
            return
        waiting = []
        for node, link in self.links.items():
            if node not in self.lost and not link.closed.is_set():
                link.send(wire.text("capture_close"))
                waiting.append(link)
        for link in waiting:
            with contextlib.suppress(ConnectionError, TimeoutError):  # a lost node's are lost
                await link.expect("capture_closed", self.timeouts.swarm.agent_control_s)
        self._capture = None

    async def control(self, op: str, space: str) -> None:
        """A fault on one space's container (kill, pause, unpause), by its node's agent."""
        node = self.placement.of[space]
        if node in self.lost:
            raise RuntimeError(f"node {node} is lost: {self.lost[node]}")
        link = self.links[node]
        link.send(wire.text("control", op=op, space=space))
        await link.expect("controlled", self.timeouts.swarm.agent_control_s)

    def _node_lost(self, node: str, why: str) -> None:
        """A node's agent is gone (its engine, its host): its spaces are failed now."""
        if node in self.lost or self._ending:
            return
        self.lost[node] = why
        link = self.links.get(node)
        if link is not None and not link.closed.is_set():  # nothing more is taken from it
            link.send_close()
        spaces = self.placement.spaces_on(node)
        self.publish({"event": "node_lost", "node": node, "why": why, "spaces": spaces})
        for space in spaces:
            self.barrier.disconnect(space, f"node {node} lost: {why}")

    # -- the end -----------------------------------------------------------------------------
    async def collect_logs(self) -> tuple[dict[str, bytes], dict[str, str]]:
        """Every space's log archive, from its node's agent; and why each one that could not
        be had is missing (its node lost, or what its agent said)."""
        out: dict[str, bytes] = {}
        missing: dict[str, str] = {}
        for node, link in self.links.items():
            if node in self.lost or link.closed.is_set():
                why = f"node {node} lost: {self.lost[node]}" if node in self.lost else \
                    f"node {node}: its agent's connection closed"
                missing.update(dict.fromkeys(self.placement.spaces_on(node), why))
                continue
            link.send(wire.text("collect_logs"))
            while True:
                header, payload = await link.expect(("logs", "no_logs", "logs_done"), 300)
                if header["type"] == "logs_done":
                    break
                if header["type"] == "no_logs":
                    missing[header["space"]] = f"node {node}: {header['why']}"
                else:
                    out[header["space"]] = payload
        return out, missing

    def report(self) -> dict:
        """What the agents cost (for run.json): the slowest node's apply time, each step a
        step's ΔQ went out (``results.summary`` makes the spread of it)."""
        return {"nodes": sorted(self.links), "apply_ms": [ms for ms in self.apply_ms if ms]}

    async def stop_spaces(self, why: str) -> None:
        """Each node stops its spaces one at a time (its engine has the same bug with many
        exits at once); the nodes at once."""
        live = [link for node, link in self.links.items()
                if node not in self.lost and not link.closed.is_set()]
        for link in live:
            link.send(wire.text("stop_spaces", reason=why))
        for link in live:
            with contextlib.suppress(TimeoutError, ConnectionError, RuntimeError):
                await link.expect("spaces_stopped", 30 + 10 * len(
                    self.placement.spaces_on(link.node)))

    async def leave(self) -> list[str]:
        """Every agent has its node's engine remove the run's containers there, its own last,
        and the manager has heard from each node that the agent's task ended: so no node still
        holds a container of the run once it is over
        (a removed service's task containers go on their own, seconds after its tasks have
        left the manager's list). Returns the nodes that did not confirm it."""
        self._ending = True  # the agents' connections close now: not a loss
        live = [link for node, link in self.links.items()
                if node not in self.lost and not link.closed.is_set()]
        for link in live:
            link.send(wire.text("leave"))
        for link in live:
            with contextlib.suppress(TimeoutError, ConnectionError, RuntimeError):
                await link.expect("leaving", self.timeouts.swarm.agent_control_s)
        if not self.agent_service or not live:
            return []
        return await asyncio.to_thread(self.swarm.wait_tasks_ended, self.agent_service,
                                       {link.node for link in live})

    def disconnect(self) -> None:
        """The end: every agent's connection closes (and each agent exits); not a loss."""
        self._ending = True
        self.endpoint.close()

    async def close(self) -> list[str]:
        """Every agent undoes its shaper's state (the connections stay, for the logs); what
        could not be undone, one line each."""
        problems = []
        for node, link in self.links.items():
            if node in self.lost or link.closed.is_set():
                continue
            link.send(wire.text("close"))
            try:
                header, _ = await link.expect("closed", 120)
                problems += [f"node {node}: {p}" for p in header["problems"]]
            except (TimeoutError, ConnectionError, RuntimeError) as e:
                problems.append(str(e))
        return problems
