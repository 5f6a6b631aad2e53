"""One experiment's life: created → starting → running ⇄ paused → stopping → stopped | failed.

:class:`ExperimentRun` ties the parts together and owns no idea of its own: bring-up
(:mod:`.bringup`), the barrier (:mod:`.barrier`), links and ΔQ (:mod:`.links`), the shaper
(:mod:`channel.shaper`) and the step loop (:mod:`.engine`). The space endpoint it serves is bound
to the experiment's management network only, and every space authenticates with its own token.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import secrets
import subprocess
import tarfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from channel.shaper import Shaper
from rune_master import conduits
from rune_master.barrier import StepBarrier
from rune_master.bringup import BringUp, compose_document, network_names, plan_spaces
from rune_master.clock import StepClock
from rune_master.definitions import Experiment
from rune_master.engine import StepEngine
from rune_master.links import LinkTable, wlan_model
from rune_master.runtime import Runtime
from runespace.protocol import SpaceAddress, SpaceConfig

SPACE_LOG_DIR = "/var/log/rune"  # where every space writes its JSON-lines logs
STATES = ("created", "starting", "running", "paused", "stopping", "stopped", "failed")


@dataclass
class RunSettings:
    image_tag: str
    mode: str
    space_port: int = 8471
    barrier_timeout_s: float = 10.0
    # barrier 0 waits for every space to start (imports, config, sockets): on a loaded 2-core
    # host 100 Python processes take minutes, so it grows with the number of spaces
    first_barrier_timeout_s: float = 120.0
    first_barrier_per_space_s: float = 1.0
    shaper_backend: str = "auto"
    compose_dir: Path = Path("compose/generated")
    logs_dir: Path = Path("results/runs")  # <logs_dir>/<experiment id>/<space>/…


@dataclass
class EventLog:
    """Every event of a run, kept for the log tarball and fanned out to live subscribers."""

    events: list[dict] = field(default_factory=list)
    subscribers: set[asyncio.Queue] = field(default_factory=set)

    def publish(self, event: dict) -> None:
        event = {"time": time.time(), **event}
        self.events.append(event)
        for queue in list(self.subscribers):
            queue.put_nowait(event)


class ExperimentRun:
    def __init__(self, experiment_id: str, experiment: Experiment, runtime: Runtime,
                 shaper_factory: Callable[[str], Shaper], settings: RunSettings) -> None:
        self.id = experiment_id
        self.experiment = experiment
        self.runtime = runtime
        self.shaper_factory = shaper_factory
        self.settings = settings
        self.state = "created"
        self.why: str | None = None
        self.log = EventLog()
        self.tokens = {s.name: secrets.token_urlsafe(24) for s in experiment.definition.spaces}
        self.directory: dict[str, SpaceAddress] = {}
        self.ready = asyncio.Event()
        self.leftovers: list[str] = []  # what teardown could not remove
        self.barrier = StepBarrier(experiment.definition.names)
        scenario = experiment.scenario
        self.robots = [s.name for s in experiment.definition.robots]
        conduits = {r: experiment.definition.peers(r) for r in self.robots}
        self.links = LinkTable(wlan_model(scenario, self.robots), self.robots, conduits,
                               np.random.default_rng(scenario.seed))
        self.clock = StepClock(scenario.step_ms / 1000.0, settings.mode)
        self.shaper: Shaper | None = None
        self.shaper_backend: str | None = None
        self.engine: StepEngine | None = None
        self._bringup = BringUp(runtime, experiment_id)
        self._task: asyncio.Task | None = None
        self._attached: set[str] = set()
        self.compose_file: Path | None = None

    # -- what a space asks ------------------------------------------------------------------
    def space_of_token(self, token: str) -> str | None:
        for name, t in self.tokens.items():
            if secrets.compare_digest(t, token):
                return name
        return None

    def config_for(self, space: str) -> SpaceConfig:
        kind = self.experiment.definition.space(space).kind
        return SpaceConfig(experiment=self.id, space=space, kind=kind,
                           step_s=self.clock.step_s, directory=list(self.directory.values()),
                           scenario=scenario_json(self.experiment))

    # -- lifecycle --------------------------------------------------------------------------
    async def start(self, serve_spaces: Callable[[str, int], asyncio.Task]) -> None:
        """Bring everything up, then step until the end; on failure, tear down what was made."""
        self._set("starting")
        try:
            nets = network_names(self.id)
            await asyncio.to_thread(self._bringup.networks, nets)
            gateway = await asyncio.to_thread(self.runtime.gateway, nets.management)
            server = serve_spaces(gateway, self.settings.space_port)
            url = f"http://{gateway}:{self.settings.space_port}"
            specs = plan_spaces(self.experiment, self.id, self.settings.image_tag, nets, url,
                                self.tokens)
            self.compose_file = await asyncio.to_thread(
                self._write_compose, compose_document(specs, nets, self.id))
            self.directory = await asyncio.to_thread(self._bringup.spaces, specs, self._progress)
            await asyncio.to_thread(self._enforce_conduits, gateway)
            await asyncio.to_thread(self._attach_shaper, nets)
        except Exception as e:
            self.log.publish({"event": "bringup_failed", "why": str(e)})
            await self.teardown()
            self._set("failed", f"bring-up failed: {e}")
            raise
        self.ready.set()
        self.engine = StepEngine(
            barrier=self.barrier, clock=self.clock, links=self.links,
            shape=self._shape_step,
            map_manager=self.experiment.map_manager.name, robots=self.robots,
            barrier_timeout_s=self.settings.barrier_timeout_s,
            first_barrier_timeout_s=self.settings.first_barrier_timeout_s
            + self.settings.first_barrier_per_space_s * len(self.experiment.definition.spaces),
            time_limit_s=self.experiment.scenario.time_limit_s, publish=self.log.publish)
        self._set("running")
        try:
            why = await self.engine.run()
            await asyncio.to_thread(self.collect_logs)
            self._set("stopped", why)
        finally:
            server.cancel()

    def pause(self) -> None:
        self._require("running")
        assert self.engine is not None
        self.engine.pause()
        self._set("paused")

    def resume(self) -> None:
        self._require("paused")
        assert self.engine is not None
        self.engine.resume()
        self._set("running")

    def stop(self, why: str = "stopped by the user") -> None:
        if self.engine is not None and self.state in ("running", "paused"):
            self._set("stopping")
            self.engine.request_stop(why)

    async def teardown(self) -> None:
        """Shaper state, then containers and networks (logs are collected before this)."""
        if self.shaper is not None:
            with contextlib.suppress(Exception):
                await asyncio.to_thread(self.shaper.close)
            self.shaper = None
        self.leftovers = await asyncio.to_thread(self._bringup.undo)
        if self.leftovers:
            self.log.publish({"event": "teardown_incomplete", "left": self.leftovers})

    # -- helpers ----------------------------------------------------------------------------
    def _shape_step(self, links: LinkTable) -> int:
        """One step's ΔQ into the shaper; robots that failed are detached first."""
        if self.shaper is None:
            return 0
        for robot in self._attached - self.barrier.live:
            with contextlib.suppress(Exception):  # its netns may be gone with its container
                self.shaper.detach(robot)
            self._attached.discard(robot)
        loss, delay, jitter, bandwidth, linked = links.matrices()
        return self.shaper.apply_matrix(links.nodes, loss, delay, jitter, bandwidth,
                                        linked=linked)

    def _enforce_conduits(self, master_ip: str) -> None:
        for space, address in self.directory.items():
            pid = self.runtime.pid(f"rune-{self.id}-{space}")
            ifname = interface_with_address(pid, address.management_ip)
            allowed = [self.directory[p].management_ip
                       for p in self.experiment.definition.peers(space)]
            conduits.enforce(pid, conduits.management_ruleset(space, ifname, master_ip, allowed))

    def _attach_shaper(self, nets) -> None:
        from channel.shaper import choose_backend

        self.shaper_backend = choose_backend(self.settings.shaper_backend)
        self.shaper = self.shaper_factory(self.shaper_backend)
        self.log.publish({"event": "shaper", "backend": self.shaper_backend})
        for i, robot in enumerate(self.robots):
            peers = {p: self.directory[p].experiment_ip for p in self.links.peers[robot]}
            pid = self.runtime.pid(f"rune-{self.id}-{robot}")
            ifname = interface_with_address(pid, self.directory[robot].experiment_ip)
            self.shaper.attach(robot, pid, ifname, peers)
            self._attached.add(robot)
            self._progress("shaper", i + 1, len(self.robots))

    def _write_compose(self, doc: dict) -> Path:
        from rune_master.bringup import write_compose

        return write_compose(doc, self.settings.compose_dir, self.id)

    def _progress(self, what: str, done: int, total: int) -> None:
        self.log.publish({"event": "progress", "what": what, "done": done, "total": total})

    def _set(self, state: str, why: str | None = None) -> None:
        self.state, self.why = state, why
        self.log.publish({"event": "state", "state": state, "why": why})

    def _require(self, state: str) -> None:
        if self.state != state:
            raise InvalidState(f"experiment {self.id} is {self.state}, not {state}")

    @property
    def logs_path(self) -> Path:
        return self.settings.logs_dir / self.id

    def collect_logs(self) -> Path:
        """Copy every space's /var/log/rune out of its container, and write the master's log."""
        folder = self.logs_path
        folder.mkdir(parents=True, exist_ok=True)
        for i, space in enumerate(self.experiment.definition.names):
            data = self.runtime.archive(f"rune-{self.id}-{space}", SPACE_LOG_DIR)
            if data:  # the archive holds "rune/…": keep what is inside it
                with tarfile.open(fileobj=io.BytesIO(data)) as tar:
                    members = [m for m in tar.getmembers() if "/" in m.name]
                    for m in members:
                        m.name = m.name.split("/", 1)[1]
                    tar.extractall(folder / space, members=members, filter="data")
            self._progress("logs", i + 1, len(self.experiment.definition.names))
        self.write_master_log()
        return folder

    def write_master_log(self) -> Path:
        path = self.logs_path / "master.jsonl"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(json.dumps(e) + "\n" for e in self.log.events))
        return path

    def logs_tarball(self) -> bytes:
        """Every space's logs and the master's, as one tar.gz (``GET …/logs``)."""
        self.write_master_log()
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w:gz") as tar:
            tar.add(self.logs_path, arcname=self.id)
        return buf.getvalue()


def interface_with_address(pid: int, ip: str | None) -> str:
    """The interface holding ``ip`` in a process's netns (Docker's ethN order is not fixed)."""
    out = subprocess.run(["nsenter", f"--net=/proc/{pid}/ns/net", "ip", "-o", "-4", "addr",
                          "show"], capture_output=True, text=True, check=True, timeout=10).stdout
    for line in out.splitlines():
        fields = line.split()
        if len(fields) > 3 and fields[3].split("/")[0] == ip:
            return fields[1].split("@")[0]
    raise RuntimeError(f"no interface with address {ip} in the netns of pid {pid}")


class InvalidState(RuntimeError):
    """A control call that the experiment's current state does not allow."""


def scenario_json(exp: Experiment) -> dict:
    """The resolved scenario as plain JSON for the spaces (dataclasses, tuples → lists)."""
    import dataclasses

    def plain(value):
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                    if f.name not in ("where", "file")}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        return value

    return plain(exp.scenario)
