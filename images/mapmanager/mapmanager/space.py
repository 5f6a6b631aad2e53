"""One step of the Map Manager (Figure 5.2): sense, send hardware messages, get messages, move.

After release k (the world at t_k, and the master's connected pairs at t_k):

1. *check updates of environment*: first sightings of obstacles within the visual range,
   neighbours that appeared or disappeared, plus the arrivals and collisions of the last step;
2. *send H/W messages*: one frame per robot over its management connection (an empty one too:
   it tells the robot that sensing for step k is over);
3. *get messages*: wait until every connected robot has reported step k (its trajectory when it
   changed), so the world moves along the plans made at t_k;
4. move every robot to t_{k+1} (capped at its max velocity), detect collisions on the way, and
   hand the positions to the master at barrier k+1.

A robot the release names as out of the run (failed or killed) is stopped first: it stays where
it is as a body of the world (:meth:`World.stop_robots`), its connection is closed and never
waited for again, it gets no frames, and the other robots are told of it as of a static disc
obstacle (``detect_obstacle`` with a single waypoint) when it comes within their visual range.

Events go to the space's JSON-lines log with the robot's position and the distance involved; one
``step`` line per step holds the step's cost in milliseconds: wall time of each part (``wait`` is
the robots' planning, not the Map Manager's work; ``own`` is everything else) and ``cpu``, the
Map Manager's CPU time in the whole step (on a loaded machine wall time also counts the time the
woken robots hold the cores).
"""

from __future__ import annotations

import datetime as dt
import math
import time
from collections import defaultdict
from collections.abc import Callable

import numpy as np

from mapmanager.management import ManagementServer
from mapmanager.position import PositionService, WorldFixes
from mapmanager.world import Collision, Sighting, StoppedSighting, World
from runespace.logs import JsonlLog
from runespace.messages import HardwareFrame, MapManagerMessage, Settings, ShapeMessage, encode
from runespace.motion import through_waypoints
from runespace.protocol import Release, SpaceConfig, WorldReport
from runespace.scenario import Scenario

REPORT_TIMEOUT_S = 5.0


#: A free-running robot's trajectory in a neighbour's detect_neighbourhood: its next waypoints
#: (a trace may hold thousands; a message at most 1,000, a line at most 60,000 bytes).
FREE_AHEAD_WAYPOINTS = 100


def robot_settings(scenario: Scenario) -> dict[str, Settings]:
    """Table 5.4 for every robot of the scenario that connects (not the free-running ones:
    their programs speak no protocol)."""
    return {r.id: Settings(id=r.id, radius=r.radius, priority=r.priority, source=r.source,
                           destination=r.destination, max_velocity=r.max_velocity)
            for r in scenario.robots if r.free is None}


class MapManagerSpace:
    def __init__(self, config: SpaceConfig, scenario: Scenario, server: ManagementServer,
                 log: JsonlLog, clock: Callable[[], float] = time.perf_counter,
                 position: PositionService | None = None) -> None:
        self.world = World.from_scenario(scenario)
        self.position = position  # the free-running spaces' (and anyone's) position service
        self.steered = {r.id for r in scenario.robots if r.free is not None and r.free.steered}
        self.server = server
        self.log = log
        self.clock = clock
        self.ips = {a.name: a.experiment_ip for a in config.directory if a.experiment_ip}
        self.horizon_s = scenario.time_limit_s
        self.news: dict[int, list[MapManagerMessage]] = defaultdict(list)  # for the next frame

    def report(self, plans: dict[str, list] | None = None) -> WorldReport:
        w = self.world
        return WorldReport(positions=w.present_positions(), velocities=w.present_velocities(),
                           arrived=w.arrived_ids(), collisions=w.collisions, plans=plans or {},
                           faulty=self.server.take_faulty())

    def step(self, release: Release) -> WorldReport:
        k, t = release.step, release.t
        cpu0, c0 = time.thread_time(), self.clock()
        if release.out:
            self._stop_out(k, t, release.out)
        steered = self._steer(k, t)
        messages = self._sense(k, t, release.connected)
        c1 = self.clock()
        quiet = self.world.stopped | self.world.free  # no frame: out of the run, or no protocol
        frames = [(rid, encode(HardwareFrame.model_construct(
                      step=k, t=t, gps=(float(self.world.position[i, 0]),
                                        float(self.world.position[i, 1])),
                      messages=messages.get(i, []))))
                  for i, rid in enumerate(self.world.ids) if not quiet[i]]
        for rid, data in frames:  # encoded first: each send wakes a robot that takes a core
            self.server.send(rid, data)
        c2 = self.clock()
        reports, late = self.server.collect(k, REPORT_TIMEOUT_S)
        c3 = self.clock()
        plans = steered
        for r in reports:
            if r.trajectory is not None:
                i = self.world.index[r.id]
                self.world.set_trajectory(i, np.array(r.trajectory))
                if (plan := self.world.trajectory(i)) is not None:  # a stopped robot has none
                    plans[r.id] = plan
        collisions, arrivals = self.world.advance(t, t + release.step_s)
        self._news(k, t + release.step_s, collisions, arrivals)
        self._publish(t + release.step_s)
        report = self.report(plans)
        c4 = self.clock()
        self.log.write("step", step=k, t=t, present=int(self.world.present.sum()),
                       reports=len(reports), late=late,
                       ms={"sense": _ms(c1 - c0), "send": _ms(c2 - c1), "wait": _ms(c3 - c2),
                           "advance": _ms(c4 - c3), "own": _ms(c4 - c3 + c2 - c0),
                           "cpu": _ms(time.thread_time() - cpu0)})
        self.log.flush()
        return report

    def _steer(self, k: int, t: float) -> dict[str, list]:
        """What the steered spaces posted since the last step, as their trajectories from
        ``t`` (speeds capped at each one's maximum velocity); their new plans."""
        if self.position is None:
            return {}
        w, plans = self.world, {}
        for space, how in self.position.take_steering().items():
            i = w.index[space]
            if w.stopped[i]:
                continue
            here = (float(w.position[i, 0]), float(w.position[i, 1]))
            vmax = float(w.vmax[i])
            if how.velocity is not None:
                vx, vy = how.velocity
                speed = math.hypot(vx, vy)
                if speed > vmax:
                    vx, vy = vx * vmax / speed, vy * vmax / speed
                h = self.horizon_s
                way = [(t, *here)] if speed == 0 else \
                    [(t, *here), (t + h, here[0] + vx * h, here[1] + vy * h)]
            else:
                speed_of = min(how.speed or vmax, vmax)
                way = through_waypoints(here, [(p[0], p[1], min(p[2], vmax)) if len(p) > 2
                                               else (p[0], p[1], speed_of) for p in how.waypoints],
                                        None, t0=t)
            w.set_trajectory(i, np.array(way, dtype=float))
            plans[space] = w.trajectory(i)
            self.log.write("steered", step=k, t=t, robot=space, position=list(here),
                           velocity=None if how.velocity is None else list(how.velocity),
                           waypoints=len(how.waypoints))
        return plans

    def _publish(self, t: float) -> None:
        """Where every robot is at ``t``, for the position service."""
        if self.position is None:
            return
        w = self.world
        if w.free.any():  # the free-running robots' ground truth, for the results
            self.log.write("free_at", t=t, positions={
                w.ids[i]: [round(float(w.position[i, 0]), 4), round(float(w.position[i, 1]), 4)]
                for i in np.flatnonzero(w.free)})
        self.position.publish(WorldFixes(w.ids, t, w.position, w.velocity, w.stopped,
                                         w.present, dt.datetime.now(dt.UTC)))

    def _stop_out(self, k: int, t: float, out: list[str]) -> None:
        """Robots out of the run: stopped where they are, and not waited for any more."""
        w = self.world
        for i in w.stop_robots(out):
            self.log.write("robot_out", step=k, t=t, robot=w.ids[i],
                           position=w.position[i].tolist())
        for rid in out:  # also one that arrived and left the field (forget is idempotent)
            if rid in w.index:
                self.server.forget(rid)

    def _sense(self, k: int, t: float, connected: list[tuple[str, str]] | None
               ) -> dict[int, list[MapManagerMessage]]:
        w = self.world
        out: dict[int, list[MapManagerMessage]] = self.news
        self.news = defaultdict(list)
        for s in w.sense_obstacles(t):
            out[s.robot].append(self._obstacle_message(s, t))
            self._log_sighting(k, t, s)
        for r in w.sense_stopped(t):
            out[r.robot].append(self._stopped_message(r, t))
            self._log_stopped_sighting(k, t, r)
        for r in w.sense_free(t):
            out[r.robot].append(self._free_message(r, t))
            self._log_stopped_sighting(k, t, r, "free_robot")
        appeared, gone = w.neighbourhood(connected)
        for a, b in appeared:
            way = w.trajectory_ahead(b, t, FREE_AHEAD_WAYPOINTS) if w.free[b] else \
                w.trajectory(b)
            out[a].append(_message(type="detect_neighbourhood", node="robot",
                                            id=w.ids[b], ip=self.ips.get(w.ids[b]),
                                            trajectory=way))
            self._log_pair("detect_neighbourhood", k, t, a, b)
        for a, b in gone:
            out[a].append(_message(type="disappear_neighbourhood", node="robot",
                                            id=w.ids[b]))
            self._log_pair("disappear_neighbourhood", k, t, a, b)
        return out

    def _obstacle_message(self, s: Sighting, t: float) -> MapManagerMessage:
        obs = self.world.obstacles
        shape = obs.shape_json(s.obstacle)
        return _message(type="detect_obstacle", node="obstacle", id=obs.ids[s.obstacle],
                        radius=float(obs.radius[s.obstacle]),
                        trajectory=obs.trajectory(s.obstacle, t, self.horizon_s),
                        shape=None if shape is None else ShapeMessage.model_construct(**shape))

    def _stopped_message(self, s: StoppedSighting, t: float) -> MapManagerMessage:
        """A stopped robot, as a static disc obstacle (a one-waypoint trajectory)."""
        w = self.world
        x, y = (float(v) for v in w.position[s.stopped])
        return _message(type="detect_obstacle", node="obstacle", id=w.ids[s.stopped],
                        radius=float(w.radius[s.stopped]), trajectory=[[t, x, y]], shape=None)

    def _news(self, k: int, t: float, collisions: list[Collision], arrivals: list[int]) -> None:
        w = self.world
        for i in arrivals:
            self.news[i].append(_message(type="management", node="robot", id=w.ids[i],
                                                  event="arrived"))
            self.log.write("arrival", step=k, t=t, robot=w.ids[i],
                           position=w.position[i].tolist())
        for c in collisions:
            for me, other in ((c.a, c.b), (c.b, c.a)):
                if me in w.index:
                    node = "robot" if other in w.index else "obstacle"
                    self.news[w.index[me]].append(MapManagerMessage(
                        type="management", node=node, id=other, event="collision"))
            self.log.write("collision", step=k, t=t, a=c.a, b=c.b, distance=round(c.distance, 4),
                           reach=c.reach, total=w.collisions)

    def _log_sighting(self, k: int, t: float, s: Sighting) -> None:
        w = self.world
        self.log.write("detect_obstacle", step=k, t=t, robot=w.ids[s.robot],
                       obstacle=w.obstacles.ids[s.obstacle],
                       position=w.position[s.robot].tolist(), distance=round(s.distance, 4),
                       gap=round(s.gap, 4))

    def _free_message(self, s: StoppedSighting, t: float) -> MapManagerMessage:
        """A free-running robot seen: a moving disc obstacle, along its trajectory ahead."""
        w = self.world
        here = [t, *(float(v) for v in w.position[s.stopped])]
        return _message(type="detect_obstacle", node="obstacle", id=w.ids[s.stopped],
                        radius=float(w.radius[s.stopped]), shape=None,
                        trajectory=w.trajectory_ahead(s.stopped, t, FREE_AHEAD_WAYPOINTS)
                        or [here])

    def _log_stopped_sighting(self, k: int, t: float, s: StoppedSighting,
                              kind: str = "stopped_robot") -> None:
        w = self.world
        self.log.write("detect_obstacle", step=k, t=t, robot=w.ids[s.robot],
                       obstacle=w.ids[s.stopped], position=w.position[s.robot].tolist(),
                       distance=round(s.distance, 4), gap=round(s.gap, 4), **{kind: True})

    def _log_pair(self, event: str, k: int, t: float, a: int, b: int) -> None:
        w = self.world
        d = float(np.linalg.norm(w.position[a] - w.position[b]))
        self.log.write(event, step=k, t=t, robot=w.ids[a], neighbour=w.ids[b],
                       position=w.position[a].tolist(), distance=round(d, 4))


def _message(**fields) -> MapManagerMessage:
    """A hardware message the Map Manager builds itself: trusted, so not validated again
    (a hundred robots' frames a step; every field comes from the validated world)."""
    if fields.get("trajectory") is not None:
        fields["trajectory"] = [tuple(w) for w in fields["trajectory"]]
    return MapManagerMessage.model_construct(**fields)


def _ms(seconds: float) -> float:
    return round(seconds * 1000.0, 3)
