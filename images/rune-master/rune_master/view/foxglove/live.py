"""``rune run --foxglove [PORT]``: a running experiment over Foxglove's WebSocket protocol.

:class:`FoxgloveLive` is a ``foxglove-sdk`` WebSocket server on 127.0.0.1 only (Foxglove's
protocol, subprotocol ``foxglove.sdk.v1``, the SDK's name for ``foxglove.websocket.v1``), with
the MCAP file's channels (:mod:`.messages`), fed by the run through two small calls:
:meth:`FoxgloveLive.step` once a step with the live view's snapshot of it and the Map Manager's
report (``/scene``, ``/plans/<robot>``), and :meth:`FoxgloveLive.event` with every event the run
publishes (``/timing`` and ``/deltaq`` from its step events, ``/faults``, the master's other
events on ``/log``). The spaces' own log lines are in their containers until the run ends, so
only the file has them.

It never holds a step up nor fails a run: a call that raises stops the server (``on_failure``
says why, once) and makes the later calls no-ops. With no client subscribed nothing is built; a
message is handed to the SDK, whose own threads send it and keep at most
``message_backlog_size`` messages for each client (the oldest dropped), so a slow client loses
messages and a vanished one is forgotten, the run goes on. It has no token: it binds to
127.0.0.1 and is read-only (no client publishing, no services, no parameters), like the results
it shows (docs/foxglove.md).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import foxglove
from foxglove.websocket import Capability

from rune_master.view.foxglove import messages as fm
from rune_master.view.frames import Scene, Snapshot
from runespace.protocol import WorldReport

HOST = "127.0.0.1"
#: Messages kept per client before the oldest are dropped (about 4 s of 100 robots' steps).
BACKLOG = 64
#: Foxglove's own default port.
DEFAULT_PORT = 8765


class FoxgloveLive:
    """One experiment's live Foxglove server (its own SDK context: its channels only)."""

    def __init__(self, scene: Scene, port: int, name: str = "rune",
                 on_failure: Callable[[str], None] = lambda why: None) -> None:
        self.scene = scene
        self.on_failure = on_failure
        self.closed = False
        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name=name, host=HOST, port=port, context=self.context,
            capabilities=[Capability.Time], message_backlog_size=BACKLOG)
        self.port: int = self.server.port
        self._channels: dict[str, foxglove.Channel] = {}
        for topic in fm.CHANNELS:
            self._channel(topic)
        self._watch: tuple[str, str] | None = None
        self._t = 0.0
        self._overruns = 0
        self.steps = 0  # steps seen
        self.sent = 0  # messages handed to the SDK

    def _channel(self, topic: str) -> foxglove.Channel:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = foxglove.Channel(
                topic, schema=fm.schema(fm.topic_schema(topic)), context=self.context)
        return ch

    def _log(self, topic: str, msg: dict, t: float) -> None:
        self._channel(topic).log(msg, log_time=fm.ns(t))
        self.sent += 1

    # -- what the run calls -------------------------------------------------------------------
    def step(self, snap: Snapshot, world: WorldReport | None) -> None:
        """Step ``snap.step`` as the live view has it, and the plans its report changed."""
        self._guarded(self._step, snap, world)

    def event(self, event: Mapping) -> None:
        """One event the run published."""
        self._guarded(self._event, event)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.server.stop()

    def _guarded(self, call: Callable[..., None], *args: object) -> None:
        if self.closed:
            return
        try:
            call(*args)
        except Exception as e:  # the SDK's or ours: the server goes, the run goes on
            self.close()
            self.on_failure(f"{type(e).__name__}: {e}")

    def _step(self, snap: Snapshot, world: WorldReport | None) -> None:
        self.steps += 1
        self._t = snap.t
        self.server.broadcast_time(fm.ns(snap.t))
        scene = self._channels["/scene"]
        if scene.has_sinks():
            scene.log(fm.scene_update(self.scene, snap.t, fm.positions_m(snap.xy), snap.state,
                                      snap.links), log_time=fm.ns(snap.t))
            self.sent += 1
        if world is not None:
            for robot, waypoints in world.plans.items():
                if robot in self.scene.index:
                    self._log(fm.PLANS + robot, fm.plan(snap.t, waypoints), snap.t)

    def _event(self, event: Mapping) -> None:
        kind = event.get("event")
        if kind == "step":
            t, k = float(event.get("t", self._t)), int(event.get("step", 0))
            self._t = t
            self._overruns += bool(event.get("overrun"))
            self._log("/timing", fm.step_timing(t, k, bool(event.get("overrun")),
                                                self._overruns, int(event.get("late", 0)),
                                                event.get("live"), event.get("arrived")), t)
            link = event.get("link")
            if link is not None and self._watch is not None:
                self._log("/deltaq", fm.link_deltaq(t, k, *self._watch, link), t)
        elif kind == "link_watch":
            self._watch = (str(event.get("src")), str(event.get("dst")))
        elif kind == "fault":
            self._log("/faults", fm.fault(self._t, event), self._t)
        elif kind != "progress":
            self._log("/log", fm.log(self._t, "master", event), self._t)

