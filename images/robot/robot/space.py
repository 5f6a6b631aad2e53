"""The robot's flow (Figure 5.3), one barrier step at a time.

Initialize: connect to the Map Manager over the management network and receive the settings
(Table 5.4), bind the application socket on the experiment network. Update, per step k: read the
Map Manager's hardware frame of step k, drain the neighbours' application messages, plan again if
needed (:class:`robot.agent.Agent`), send the trajectory to the neighbours — when it changed, to a
neighbour that just appeared, and every ``REFRESH_STEPS`` steps to each neighbour that gives way
to it (lower priority, or not yet heard), each pair at its own phase (so that a lost datagram is
repaired within a second of emulated time, without a message per neighbour per step and without
every robot refreshing in the same step) — report to the Map Manager, and log the step.
With ``network.flows`` it also probes its watched flows (``flows.py``); a forwarding robot with
``network.routing: babel`` runs babeld from start-up to the Stop (``routing.py``).
"""

from __future__ import annotations

import time
import zlib

import numpy as np

from robot.agent import Agent, Outcome
from robot.flows import FlowProbes
from robot.hello import Hellos
from robot.planner import PlannerParams
from robot.routing import Babel, interface_with
from runespace.logs import JsonlLog
from runespace.messages import (
    APPLICATION_PORT,
    MANAGEMENT_PORT,
    HardwareFrame,
    RobotApplicationMessage,
)
from runespace.network import ApplicationSocket, ManagementLink
from runespace.protocol import Release, SpaceConfig
from runespace.scenario import Scenario

REFRESH_STEPS = 4
FRAME_TIMEOUT_S = 10.0
#: The step log is written out every few steps, not every step: a system call less per robot
#: per step, and a killed robot loses at most the last few lines (a stop or a crash flushes all).
LOG_FLUSH_STEPS = 4
#: The parts of a robot's step CPU, in the order they happen (the module's docstring).
CPU_PARTS = ("barrier", "frame", "hardware", "application", "update", "send", "report", "log")


def _prefix_of(ip: str) -> int:
    """The prefix length of the interface holding ``ip`` (its subnet's broadcast address)."""
    return interface_with(ip)[1].network.prefixlen


class RobotSpace:
    def __init__(self, config: SpaceConfig, log: JsonlLog, management_port: int = MANAGEMENT_PORT,
                 application_port: int = APPLICATION_PORT) -> None:
        self.config = config
        self.log = log
        me = next(a for a in config.directory if a.name == config.space)
        mm = next(a for a in config.directory if a.kind == "map_manager")
        self.link = ManagementLink.connect(mm.management_ip, management_port, config.space,
                                           log.write)
        settings = self.link.settings(timeout_s=120.0)
        log.write("settings", **settings.model_dump())
        self.app = ApplicationSocket(me.experiment_ip or me.management_ip, application_port,
                                     log.write)
        scenario = Scenario.from_json(config.scenario)
        network = scenario.network
        my_ip = me.experiment_ip or me.management_ip
        self.babel: Babel | None = None
        if network.routing == "babel" and config.space in network.forwarding:
            self.babel = Babel(my_ip, log.path.parent)
            log.write("routing", daemon="babel", interface=self.babel.start())
        addresses = {a.name: a.experiment_ip for a in config.directory if a.experiment_ip}
        self.flows = (FlowProbes(config.space, my_ip, network.flows, addresses, log.write)
                      if network.flows else None)
        self.hellos = (Hellos(config.space, my_ip, _prefix_of(my_ip), network.hello_hz,
                              scenario.step_s, addresses) if network.hello_hz else None)
        seed = [scenario.seed, zlib.crc32(config.space.encode())]
        self.agent = Agent(settings, PlannerParams.of(scenario.planner),
                           np.random.default_rng(seed),
                           leave_on_arrival=scenario.on_arrival == "leave")
        self.position = settings.source
        self._cpu_end: float | None = None  # process time when the last step ended
        self._log_cpu_ms = 0.0
        self._early: HardwareFrame | None = None  # the frame await_frame had before the release
        self._early_cpu_ms = 0.0

    def await_frame(self, k: int) -> None:
        """Once the arrival at barrier k is sent and before its release is read (run_steps'
        ``meanwhile``): the Map Manager sends frame k only after the master released it, so
        when it is here the release is too, and the robot is woken once a step instead of
        twice. A timeout (the master paused, or slow to release) or the Map Manager gone (the
        run stopping: it is stopped first) leaves the frame to :meth:`step`, after the
        release or the Stop has been read."""
        c0 = time.process_time()
        try:
            self._early = self.link.frame(k, FRAME_TIMEOUT_S)
        except ConnectionError:
            self._early = None
        self._early_cpu_ms = (time.process_time() - c0) * 1e3

    def step(self, release: Release) -> None:
        k, t = release.step, release.t
        clock = time.process_time
        cpu0 = clock()
        frame, self._early = self._early, None
        if frame is None or frame.step < k:
            frame = self.link.frame(k, FRAME_TIMEOUT_S)
        c_frame = clock()
        appeared: list[str] = []
        if frame is None:
            self.log.write("frame_missing", step=k)
        else:
            self.position = frame.gps
            appeared = self.agent.hardware(frame)
            for m in frame.messages:
                fields = m.model_dump(exclude_none=True, exclude={"trajectory"})
                if "event" in fields:
                    fields["what"] = fields.pop("event")
                self.log.write("hardware", step=k, t=t, **fields)
        c_hardware = clock()
        for message in self.app.drain():
            self.agent.application(message)
        c_application = clock()
        was_arrived = self.agent.arrived
        outcome = self.agent.update(k, t, self.position)
        c_update = clock()
        self._send(k, outcome, appeared, was_arrived)
        flows = self._flows(k)
        c_send = clock()
        trajectory = self.agent.trajectory
        self.link.report(k, trajectory.to_list() if outcome.changed and trajectory else None)
        c_report = clock()
        marks = (cpu0, c_frame, c_hardware, c_application, c_update, c_send, c_report)
        parts = {name: round((b - a) * 1e3, 3)
                 for name, a, b in zip(CPU_PARTS[1:-1], marks[:-1], marks[1:], strict=True)}
        # the early frame's CPU counts as the frame's, not the barrier's
        early, self._early_cpu_ms = self._early_cpu_ms, 0.0
        parts["frame"] = round(parts["frame"] + early, 3)
        parts = {"barrier": round((cpu0 - self._cpu_end) * 1e3 - early, 3)
                 if self._cpu_end is not None else None, **parts, "log": self._log_cpu_ms}
        self._log_step(k, t, release.step_s, outcome,
                       c_report - cpu0 + (self._log_cpu_ms + early) / 1e3, parts, flows)
        self._cpu_end = clock()
        self._log_cpu_ms = round((self._cpu_end - c_report) * 1e3, 3)

    def _send(self, k: int, outcome: Outcome, appeared: list[str], was_arrived: bool) -> None:
        trajectory = self.agent.trajectory
        if trajectory is None or was_arrived:
            return
        new = set(appeared)
        to = {p: ip for p, ip in self.agent.neighbours.items()
              if outcome.changed or p in new or (self._refresh_due(k, p) and self._heeds(p))}
        if not to:
            return
        s = self.agent.settings
        message = RobotApplicationMessage(id=s.id, priority=s.priority, radius=s.radius,
                                          trajectory=trajectory.to_list(), seq=0, step=k,
                                          leaves=self.agent.leaves_at_end,
                                          waiting=self.agent.retry_at is not None)
        self.app.send(to, message)

    def _flows(self, k: int) -> dict[str, object]:
        """The watched flows' probes and the hellos of this step, and those that arrived."""
        fields: dict[str, object] = self.hellos.step(k) if self.hellos is not None else {}
        if self.flows is None:
            return fields
        if sent := self.flows.send(k):
            fields["flow_sent"] = sent
        if got := self.flows.drain():
            fields["flow_received"] = got
        return fields

    def close(self) -> None:
        """At the Stop: the routing daemon ends with the robot."""
        if self.babel is not None:
            self.babel.stop()
            self.log.write("routing_stopped", daemon="babel", exit_code=self.babel.exit_code())

    def _heeds(self, peer: str) -> bool:
        """Does ``peer`` plan round this robot? Only lower priorities give way, so a refresh
        to a neighbour known to rank higher would repair nothing it uses (a changed plan still
        goes to every neighbour, as in the thesis)."""
        known = self.agent.robots.get(peer)
        mine = self.agent.settings.priority
        return known is None or known.priority is None or known.priority <= mine

    def _refresh_due(self, k: int, peer: str) -> bool:
        """Every REFRESH_STEPS steps per pair, at a phase of its own: refreshes of all robots
        to all neighbours in one step would be one burst of n² datagrams through the shaper."""
        phase = zlib.crc32(f"{self.config.space}>{peer}".encode()) % REFRESH_STEPS
        return k % REFRESH_STEPS == phase

    def _log_step(self, k: int, t: float, step_s: float, outcome: Outcome, cpu_s: float,
                  cpu_parts: dict[str, float | None], flows: dict[str, object]) -> None:
        traffic = self.app.take_traffic()
        fields = {"step": k, "t": t, "cpu_ms": round(cpu_s * 1e3, 3), "cpu": cpu_parts,
                  "position": list(self.position),
                  "velocity": list(self.agent.velocity(t, step_s)), "state": self.agent.state,
                  "neighbours": len(self.agent.neighbours)}
        if outcome.planned:
            fields.update(plan_ms=round(outcome.plan_ms or 0.0, 3), found=outcome.found)
            if outcome.reason:
                fields["reason"] = outcome.reason
        for name in ("sent", "received", "lost"):
            counts = {p: n for p, n in getattr(traffic, name).items() if n}
            if counts:
                fields[name] = counts
        if traffic.dropped:
            fields["dropped"] = traffic.dropped
        fields.update(flows)
        self.log.write("step", **fields)
        if k % LOG_FLUSH_STEPS == 0:
            self.log.flush()
