"""One node's spaces on its own engine: their containers, and what is done in their namespaces.

On one engine the master does it itself (:mod:`rune_master.site.engine_site`); across a swarm
each node's agent (``rune agent``) does it for the spaces on its node, with the same code:

* :class:`NodeWork`, inside the namespaces: a space is described by a :class:`SpaceOnNode` (its
  namespace, addresses, what its CONDUITs allow); the CONDUIT table on its management side,
  the shaper on its experiment interface, each step's ΔQ, robots that failed detached, all of
  it undone at the end;
* :class:`NodeSpaces`, the containers on the node's engine: a fault's kill, pause or thaw, the
  stop one at a time (:func:`stop_one_at_a_time`), each space's log archive.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import tarfile
import threading
import time
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from channel.capture.capture import Capture
from channel.capture.taps import open_taps
from channel.deltaq import DeltaQMatrix
from channel.netns import LocalNetns, Netns, NetnsError, bridge_port
from channel.shaper import Shaper, ShaperError
from rune_master.defaults import TIMEOUTS, Timeouts
from rune_master.site import conduits
from rune_master.site.resources import ExitStatus
from runespace.logs import SPACE_LOG_DIR
from runespace.scenario import Capture as CaptureSpec

Progress = Callable[[str, int, int], None]


async def stop_one_at_a_time(spaces: Iterable[str], robots: Collection[str],
                             tell: Callable[[str], bool],
                             wait_stopped: Callable[[str, float], bool],
                             stopped: Callable[[str], None] = lambda space: None,
                             progress: Progress = lambda what, done, total: None,
                             detach: Detach | None = None,
                             exit_timeout_s: float = Timeouts.space_exit_s) -> None:
    """Each space is told to stop (``tell``: True if it was waiting at the barrier, so on its
    way out), and has exited (``wait_stopped``) before the next is told; the Map Manager
    first, then the robots. Docker 20.10 miscounts the endpoints of a network when many of
    its containers exit at once (moby/moby#42119; measured here: 5 of 92 such teardowns of 50
    containers left a network it would not remove, none of 40 one at a time). The Map Manager
    goes first because a robot at the barrier waits on its frame before it reads the release
    (robot.space.RobotSpace.await_frame): the Map Manager's exit closes that connection, and
    the robot turns to the barrier, where its Stop comes. A space that was not at the barrier
    (mid-step: in a run stopped between two barriers, often the Map Manager, which waits on
    the robots' reports) gets its Stop when it arrives: it is waited for after the others, so
    that its logs are copied once it has written its last line (they were copied while it
    ran, without it). ``stopped(space)`` is called for each space that has exited.

    With ``detach``, the next robot's experiment endpoint is taken off while the space before
    it exits, if that robot waits at the barrier (it sends nothing more on that network). An
    exit releases a robot's two endpoints one after the other, and the engine does the next
    robot's detach alongside the release of this one's management endpoint (``make
    bench-exit``, ``pipelined``): each network still has one endpoint going at a time, as the
    miscount needs. A robot that still has its experiment endpoint (it was mid-step when it
    was looked at) is let exit alone."""
    order = sorted(spaces, key=lambda s: s in robots)  # stable: the rest, then the robots
    later: list[str] = []
    done = 0
    detaching: dict[str, asyncio.Future[None]] = {}

    async def wait_for(space: str, timeout_s: float) -> None:
        nonlocal done
        if await asyncio.to_thread(wait_stopped, space, timeout_s):
            stopped(space)
        done += 1
        progress("stopping spaces", done, len(order))

    for i, space in enumerate(order):
        bare = space not in robots  # no experiment endpoint of its own left when it exits
        if space in detaching:
            await detaching.pop(space)
            bare = True
        elif detach is not None and not bare and detach.waiting(space):
            # not taken off beside the exit before it (that space still had its endpoint)
            await asyncio.to_thread(detach.off, space)
            bare = True
        after = order[i + 1] if i + 1 < len(order) else None
        if detach is not None and bare and after in robots and detach.waiting(after):
            detaching[after] = asyncio.ensure_future(asyncio.to_thread(detach.off, after))
        if tell(space):
            await wait_for(space, exit_timeout_s)
        else:
            later.append(space)
    # those told mid-step go on their own time, together: one timeout for all of them (a
    # space failed for hanging may never arrive)
    deadline = time.monotonic() + exit_timeout_s
    for space in later:
        await wait_for(space, max(0.0, deadline - time.monotonic()))


@dataclass(frozen=True)
class Detach:
    """How :func:`stop_one_at_a_time` takes a robot off the experiment network before it
    exits: ``waiting(space)``, whether it waits at the barrier; ``off(space)``, take it off
    (best effort: a failure leaves the endpoint to the exit)."""

    waiting: Callable[[str], bool]
    off: Callable[[str], None]


@dataclass(frozen=True)
class SpaceOnNode:
    """One space as its node's work needs it."""

    name: str
    netns: Netns
    management_ip: str
    experiment_ip: str | None  # robots only
    may_send_to: tuple[str, ...]  # management addresses of the spaces its CONDUITs name
    peers: Mapping[str, str] = field(default_factory=dict)  # robot peers → experiment address
    forwarding: bool = False  # holds CAP_NET_ADMIN: its CONDUITs are kept on the bridge too
    #: (management address, TCP port) of the testbed's services it may always reach, CONDUIT
    #: or none: a robot's, the Map Manager's position endpoint and gpsd (docs/spaces.md)
    services: tuple[tuple[str, int], ...] = ()

    def wire(self) -> dict:
        """As the master tells a node's agent (its namespace is the agent's to find)."""
        return {"name": self.name, "management_ip": self.management_ip,
                "experiment_ip": self.experiment_ip, "may_send_to": list(self.may_send_to),
                "peers": dict(self.peers), "forwarding": self.forwarding,
                "services": [list(x) for x in self.services]}

    @classmethod
    def from_wire(cls, data: Mapping, netns: Netns) -> SpaceOnNode:
        return cls(name=data["name"], netns=netns, management_ip=data["management_ip"],
                   experiment_ip=data["experiment_ip"],
                   may_send_to=tuple(data["may_send_to"]), peers=dict(data["peers"]),
                   forwarding=bool(data.get("forwarding", False)),
                   services=tuple((str(ip), int(port))
                                  for ip, port in data.get("services", ())))


class NodeWork:
    """The spaces of one node: CONDUIT rules at bring-up, the shaper every step."""

    def __init__(self, shaper: Shaper, barrier_ip: str, host: Netns | None = None) -> None:
        self.shaper = shaper
        self.barrier_ip = barrier_ip  # where the spaces reach the barrier endpoint
        self.attached: set[str] = set()
        self._host = host  # where the bridges are (default: this process's namespace)
        self.guards: list[str] = []  # the forwarding robots' management ports guarded

    @property
    def host(self) -> Netns:
        if self._host is None:
            self._host = LocalNetns.own()
        return self._host

    def prepare(self, spaces: Sequence[SpaceOnNode],
                progress: Progress = lambda what, done, total: None,
                gone: Callable[[str], bool] = lambda space: False) -> None:
        """Every space's CONDUIT table, then the shaper on every robot's experiment interface.
        A space whose preparing fails because it is ``gone`` (a free-running program that has
        already exited: its namespace with it) is passed over; any other failure is raised."""
        left = []
        for i, s in enumerate(spaces):
            try:
                ifname = s.netns.interface_with(s.management_ip)
                exp_ifname = s.netns.interface_with(s.experiment_ip) if s.experiment_ip \
                    else None
                conduits.enforce(s.netns, conduits.management_ruleset(
                    s.name, ifname, self.barrier_ip, s.may_send_to, exp_ifname, s.services))
                if s.forwarding:
                    self._guard(s, ifname)
                left.append(s)
            except (NetnsError, RuntimeError, OSError):
                if not gone(s.name):
                    raise
            progress("conduits", i + 1, len(spaces))
        robots = [s for s in left if s.experiment_ip]
        for i, s in enumerate(robots):
            assert s.experiment_ip is not None
            try:
                self.shaper.attach(s.name, s.netns, s.netns.interface_with(s.experiment_ip),
                                   s.peers)
                self.attached.add(s.name)
            except (ShaperError, NetnsError, OSError):
                if not gone(s.name):
                    raise
            progress("shaper", i + 1, len(robots))

    def open_taps(self, capture: Capture, spec: CaptureSpec, robots: Sequence[SpaceOnNode],
                  progress: Progress = lambda what, done, total: None) -> None:
        """The captured robots' taps (``spec.taps``), where this node's shaper leaves their
        packets unshaped and shaped (``channel.capture.taps``), into ``capture``."""
        for i, s in enumerate(robots):
            assert s.experiment_ip is not None
            ifname = s.netns.interface_with(s.experiment_ip)
            for kind, tap, link_type in open_taps(self.shaper, s.name, s.netns, ifname,
                                                  spec.taps, spec.snaplen):
                capture.add(s.name, kind, tap, link_type)
            progress("capture", i + 1, len(robots))

    def _guard(self, s: SpaceOnNode, ifname: str) -> None:
        """A forwarding robot's CONDUITs on the management bridge, out of its reach."""
        try:
            port = bridge_port(s.netns, ifname, self.host)
        except NetnsError as err:
            raise RuntimeError(f"{s.name}: conduit guard: {err}") from err
        conduits.enforce(self.host, conduits.bridge_guard(
            s.name, port.name, (*s.may_send_to, *(ip for ip, _ in s.services))))
        self.guards.append(port.name)

    def shape(self, matrix: DeltaQMatrix, live: set[str]) -> int:
        """One step's ΔQ; robots that are no longer live are detached first."""
        for robot in self.attached - live:
            with contextlib.suppress(ShaperError, NetnsError):  # its netns may be gone
                self.shaper.detach(robot)
            self.attached.discard(robot)
        return self.shaper.apply_matrix(matrix)

    def close(self, namespaces_going: bool = False) -> list[str]:
        """Undo the shaper's state (``namespaces_going``: only this side of it, for the
        namespaces go with their containers); what could not be undone, one line each."""
        problems = []
        for port in self.guards:  # on the host: they never go with a container
            try:
                conduits.remove_guard(self.host, port)
            except (NetnsError, OSError) as e:
                problems.append(str(e))
        self.guards.clear()
        try:
            self.shaper.close(namespaces_going)
        except (ShaperError, OSError) as e:
            problems.append(str(e))
        finally:
            self.attached.clear()
        return problems


class NodeEngine(Protocol):
    """What one node's spaces need of the engine they run on (``DockerRuntime`` has it)."""

    def control(self, container: str, op: str) -> None: ...
    def wait_stopped(self, container: str, timeout_s: float) -> bool: ...
    def archive(self, container: str, path: str) -> bytes | None: ...
    def detach(self, container: str, network: str) -> None: ...
    def terminate(self, container: str) -> None: ...
    def program_output(self, container: str) -> bytes | None: ...
    def exit_status(self, container: str) -> ExitStatus | None: ...


#: A free-running space's log: its program's stdout and stderr as the engine kept them (it
#: writes nothing to /var/log/rune), and how it ended.
FREE_OUTPUT, FREE_EXIT = "output.log", "exit.json"


def free_archive(output: bytes, status: ExitStatus | None) -> bytes:
    """A tar of what a free-running space leaves, as a space's log folder would come."""
    buf = io.BytesIO()
    state = {"running": True} if status is None else status.as_json()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name, data in ((FREE_OUTPUT, output),
                           (FREE_EXIT, (json.dumps(state) + "\n").encode())):
            info = tarfile.TarInfo(f"rune/{name}")
            info.size, info.mtime = len(data), int(time.time())
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


class FreeWatch:
    """The free-running spaces' programs while the run steps (no barrier would notice one
    exit): each container looked at every :data:`FREE_WATCH_S`, and an exit reported once,
    ``exited(space, status, finished_at)``, from the watch's own thread."""

    def __init__(self, engine: NodeEngine, containers: Mapping[str, str],
                 exited: Callable[[str, int, str], None], every_s: float | None = None) -> None:
        self.engine = engine
        self.containers = dict(containers)
        self.exited = exited
        self.every_s = FREE_WATCH_S if every_s is None else every_s
        self.seen: dict[str, ExitStatus] = {}
        self._lock = threading.Lock()  # the watch's thread and a step's shaping both poll
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="free-watch", daemon=True)
        self._thread.start()

    def poll(self) -> set[str]:
        """Look at every container now: the spaces found exited this time (each reported)."""
        found = set()
        with self._lock:
            for space, container in self.containers.items():
                if space in self.seen:
                    continue
                with contextlib.suppress(Exception):  # the engine busy: next round
                    status = self.engine.exit_status(container)
                    if status is not None:
                        self.seen[space] = status
                        found.add(space)
                        self.exited(space, status.code, status.finished_at)
        return found

    def gone(self) -> set[str]:
        with self._lock:
            return set(self.seen)

    def _run(self) -> None:
        while True:
            self.poll()
            if self._stop.wait(self.every_s):
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


#: How often the free-running spaces' containers are looked at (a run reacts to an exit at
#: the step after the next look).
FREE_WATCH_S = 1.0


class NodeSpaces:
    """The spaces of one node, on its own engine: ``containers`` maps each space to its
    container there; ``robots`` are those among them with an experiment interface; ``free``
    the free-running ones (no barrier: a SIGTERM tells them to stop, and their log is the
    program's output)."""

    def __init__(self, engine: NodeEngine, containers: Mapping[str, str],
                 robots: Collection[str], timeouts: Timeouts = TIMEOUTS,
                 free: Collection[str] = ()) -> None:
        self.engine = engine
        self.containers = dict(containers)
        self.robots = frozenset(robots)
        self.free = frozenset(free)
        self.timeouts = timeouts

    def control(self, op: str, space: str) -> None:
        """A fault on one space's container: ``kill``, ``pause`` or ``unpause``."""
        self.engine.control(self.containers[space], op)

    async def stop(self, tell: Callable[[str], bool], *,
                   waiting: Callable[[str], bool] | None = None, network: str | None = None,
                   stopped: Callable[[str], None] = lambda space: None,
                   progress: Progress = lambda what, done, total: None) -> None:
        """Each space told (``tell``) and exited before the next (:func:`stop_one_at_a_time`);
        with ``waiting`` and ``network``, each robot that waits at the barrier is taken off
        that network while the space before it exits."""
        detach = None if waiting is None or network is None else Detach(
            waiting, lambda space: self.engine.detach(self.containers[space], network))
        def told(space: str) -> bool:
            if space not in self.free:
                return tell(space)
            with contextlib.suppress(Exception):  # one that already exited is on its way
                self.engine.terminate(self.containers[space])
            return True

        await stop_one_at_a_time(
            list(self.containers), self.robots, tell=told,
            wait_stopped=lambda space, timeout_s: self.engine.wait_stopped(
                self.containers[space], timeout_s),
            stopped=stopped, progress=progress, detach=detach,
            exit_timeout_s=self.timeouts.space_exit_s)

    def archive(self, space: str) -> bytes | None:
        """A tar of the space's log folder, or None when its container is gone."""
        container = self.containers[space]
        if space in self.free:
            output = self.engine.program_output(container)
            if output is None:
                return None
            return free_archive(output, self.engine.exit_status(container))
        return self.engine.archive(container, SPACE_LOG_DIR)
