"""The SDK: a robot for the testbed in three methods, shaped like a RUNE space module.

RUNE loaded a space as a shared object with ``initialize``, ``iteration`` and ``finalize``
(the thesis' Appendix C). A robot written against this module is a subclass of :class:`Robot`
with the same three methods, and :func:`run` is its container's main; everything of the space
protocol (docs/spaces.md) is done here, in this order:

* **initialize**: the configuration from the master (the protocol version stated, a master of
  another version ends the space), the connection to the Map Manager and its settings (Table
  5.4: ``self.settings``), the UDP socket on the experiment network; then ``initialize()``; then
  barrier 0;
* **iteration**, once a step k: the Map Manager's hardware frame of step k (Table 5.1) and the
  neighbours' application messages (Table 5.3) that arrived since step k−1 are handed to
  ``iteration(step)``, which may send messages to its neighbours (:meth:`Robot.tell`) and
  returns its new trajectory (or None: unchanged); the SDK reports it to the Map Manager (Table
  5.2), writes the step's line to the log, and arrives at barrier k+1;
* **finalize**: when the master stops the run, ``finalize(why)``, then the log is closed.

A crash in any of them is written to the space's log with its traceback, as the master collects
it. Example: ``examples/straight-robot/robot.py``; docs/sdk.md.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn

from runespace.barrier_client import SpaceIdentity
from runespace.logs import LOG_DIR, JsonlLog
from runespace.messages import (
    APPLICATION_PORT,
    MANAGEMENT_PORT,
    HardwareFrame,
    MapManagerMessage,
    RobotApplicationMessage,
    Settings,
)
from runespace.network import ApplicationSocket, ManagementLink
from runespace.protocol import PROTOCOL_VERSION, Release, SpaceConfig
from runespace.startup import exit_now, log_crash, run_steps, start

__all__ = ["PROTOCOL_VERSION", "Robot", "Step", "run", "serve"]

Point = tuple[float, float]
Waypoint = Sequence[float]  # [t, x, y]: emulated seconds, metres

#: How long a step waits for the Map Manager's frame after the release (it sends it at once).
FRAME_TIMEOUT_S = 10.0
SETTINGS_TIMEOUT_S = 120.0


@dataclass(frozen=True)
class Step:
    """What the robot's hardware and radio say at step k, which covers [t, t + step_s)."""

    k: int
    t: float
    step_s: float
    gps: Point  # where the Map Manager has the robot at t
    messages: list[MapManagerMessage] = field(default_factory=list)  # Table 5.1, this step
    received: list[RobotApplicationMessage] = field(default_factory=list)  # Table 5.3
    frame_missing: bool = False  # no frame came (the Map Manager is gone or late): gps is old


class Robot:
    """Override :meth:`initialize`, :meth:`iteration` and :meth:`finalize`.

    Set by the SDK before ``initialize``: ``config`` (the master's :class:`SpaceConfig`, with the
    resolved scenario), ``settings`` (Table 5.4: id, radius, priority, source, destination,
    max_velocity), ``log`` (this space's JSON-lines log: ``self.log.write(event, **fields)``).
    Kept by the SDK: ``neighbours`` (id → experiment address, from detect/disappear
    neighbourhood), ``arrived`` (the Map Manager said so), ``state`` (logged each step; set it).
    """

    config: SpaceConfig
    settings: Settings
    log: JsonlLog

    def __init__(self) -> None:
        self.neighbours: dict[str, str] = {}
        self.arrived = False
        self.state = "idle"
        self._socket: ApplicationSocket | None = None
        self._step = 0

    # -- what a robot writes ----------------------------------------------------------------
    def initialize(self) -> None:
        """Once, after the settings came and before barrier 0."""

    def iteration(self, step: Step) -> list[Waypoint] | None:
        """One step: read the frame, act, return the new trajectory (None: unchanged)."""
        return None

    def finalize(self, why: str) -> None:
        """Once, when the master has stopped the run (``why``: its reason)."""

    # -- what a robot may call --------------------------------------------------------------
    def tell(self, trajectory: Iterable[Waypoint], to: Iterable[str] | None = None, *,
             leaves: bool = True, waiting: bool = False) -> None:
        """Send this robot's trajectory (Table 5.3) to the neighbours ``to`` (default: all of
        them), over the shaped experiment network. ``leaves``: it ends at the destination,
        where this robot leaves the field; ``waiting``: this robot stands and cannot give way."""
        if self._socket is None:
            raise RuntimeError("tell() before initialize: the robot has no socket yet")
        names = self.neighbours if to is None else to
        peers = {p: self.neighbours[p] for p in names if p in self.neighbours}
        if not peers:
            return
        s = self.settings
        message = RobotApplicationMessage(id=s.id, priority=s.priority, radius=s.radius,
                                          trajectory=[tuple(w) for w in trajectory], seq=0,
                                          step=self._step, leaves=leaves, waiting=waiting)
        self._socket.send(peers, message)


class _Loop:
    """The SDK's side of one robot: its two sockets and the step as the protocol has it."""

    def __init__(self, robot: Robot, config: SpaceConfig, log: JsonlLog, management_port: int,
                 application_port: int) -> None:
        self.robot = robot
        me = next(a for a in config.directory if a.name == config.space)
        mm = next(a for a in config.directory if a.kind == "map_manager")
        self.link = ManagementLink.connect(mm.management_ip, management_port, config.space,
                                           log.write)
        robot.config, robot.log = config, log
        robot.settings = self.link.settings(timeout_s=SETTINGS_TIMEOUT_S)
        log.write("settings", **robot.settings.model_dump())
        robot._socket = ApplicationSocket(me.experiment_ip or me.management_ip,
                                          application_port, log.write)
        self.position: Point = robot.settings.source
        self._early: HardwareFrame | None = None

    def close(self) -> None:
        self.link.close()
        if self.robot._socket is not None:
            self.robot._socket.close()

    def await_frame(self, k: int) -> None:
        """While the arrival at k waits for its release: the Map Manager sends frame k only
        after the release, so the robot is woken once a step (``run_steps``' meanwhile)."""
        try:
            self._early = self.link.frame(k, FRAME_TIMEOUT_S)
        except ConnectionError:
            self._early = None

    def step(self, release: Release) -> None:
        robot, k = self.robot, release.step
        frame, self._early = self._early, None
        if frame is None or frame.step < k:
            frame = self.link.frame(k, FRAME_TIMEOUT_S)
        messages = [] if frame is None else frame.messages
        if frame is not None:
            self.position = frame.gps
        for m in messages:
            if m.type == "detect_neighbourhood" and m.ip:
                robot.neighbours[m.id] = m.ip
            elif m.type == "disappear_neighbourhood":
                robot.neighbours.pop(m.id, None)
            elif m.type == "management" and m.event == "arrived" and m.id == robot.settings.id:
                robot.arrived = True
        assert robot._socket is not None
        robot._step = k
        step = Step(k, release.t, release.step_s, self.position, messages,
                    robot._socket.drain(), frame_missing=frame is None)
        trajectory = robot.iteration(step)
        self.link.report(k, None if trajectory is None else [list(w) for w in trajectory])
        if robot.arrived:
            robot.state = "arrived"
        robot.log.write("step", step=k, t=release.t, position=list(self.position),
                        state=robot.state, neighbours=len(robot.neighbours))
        if k % 4 == 0:
            robot.log.flush()


def serve(robot: Robot, me: SpaceIdentity | None = None, *,
          management_port: int = MANAGEMENT_PORT, application_port: int = APPLICATION_PORT,
          log_dir: Path = LOG_DIR) -> int:
    """Take part in the run as ``robot`` until the master stops it; the exit status (0, or 1
    after a crash, which is in the log). A master of another protocol version ends it with
    ``SystemExit(1)``, both versions in the log."""
    me = me or SpaceIdentity.from_env()
    config, log = start(me, log_dir=log_dir)
    code = 0
    try:
        try:
            loop = _Loop(robot, config, log, management_port, application_port)
            robot.initialize()
        except Exception:
            log_crash(log, "initialize")
            raise
        log.flush()
        reasons: list[str] = []
        run_steps(me, log, None, loop.step, meanwhile=loop.await_frame,
                  on_stop=reasons.append)
        try:
            robot.finalize(reasons[0] if reasons else "stopped")
        except Exception:
            log_crash(log, "finalize")
            code = 1
        loop.close()
    except Exception as e:
        print(f"{me.space}: {type(e).__name__}: {e}", file=sys.stderr)
        code = 1
    finally:
        log.close()
    return code


def run(robot: Robot) -> NoReturn:
    """The container's main: ``if __name__ == "__main__": run(MyRobot())``."""
    exit_now(serve(robot))
