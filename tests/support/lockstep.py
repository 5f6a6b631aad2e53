"""The spaces' step, in one process: the real robots' Agents and the real Map Manager's World.

Per step, as in docs/design.md's "One step": the world senses (obstacles coming into visual
range, with their shapes; neighbours from an ideal radio, every pair of robots connected), each
robot reads its frame and the application messages its neighbours sent the step before, plans if
it needs to and sends a changed trajectory to every neighbour (and its trajectory to a neighbour
that just appeared), and the world moves everyone to the next step and counts collisions. No
sockets, no containers, no clock: with a planner budgeted in expansions (:func:`by_expansions`)
a run depends on its seeds alone, so a unit test can reproduce what a run of the testbed did.
"""

from __future__ import annotations

import dataclasses
import zlib
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from mapmanager.world import Collision, World
from robot.agent import Agent, Planner
from robot.planner import PlannerParams, PlanningProblem, PlanResult, plan
from runespace.messages import (
    HardwareFrame,
    MapManagerMessage,
    RobotApplicationMessage,
    Settings,
    ShapeMessage,
)
from runespace.scenario import Scenario


def by_expansions(expansions: int) -> Planner:
    """The planner with its budget in expansions, not CPU time: the same result on any machine."""
    def planner(problem: PlanningProblem, rng: np.random.Generator) -> PlanResult:
        bounded = dataclasses.replace(problem.params, t=1e9, max_expansions=expansions)
        return plan(dataclasses.replace(problem, params=bounded), rng)
    return planner


@dataclass
class Lockstep:
    scenario: Scenario
    params: PlannerParams
    planner: Planner
    world: World = field(init=False)
    agents: dict[str, Agent] = field(init=False)
    collisions: list[tuple[float, Collision]] = field(default_factory=list)
    step: int = 0
    _heard: dict[str, list[RobotApplicationMessage]] = field(default_factory=dict)
    _news: dict[str, list[MapManagerMessage]] = field(default_factory=lambda: defaultdict(list))

    def __post_init__(self) -> None:
        sc = self.scenario
        self.world = World.from_scenario(sc)
        self.agents = {
            r.id: Agent(Settings(id=r.id, radius=r.radius, priority=r.priority, source=r.source,
                                 destination=r.destination, max_velocity=r.max_velocity),
                        self.params, np.random.default_rng([sc.seed, zlib.crc32(r.id.encode())]),
                        leave_on_arrival=sc.on_arrival == "leave", planner=self.planner)
            for r in sc.robots}
        self._heard = {rid: [] for rid in self.agents}

    @property
    def t(self) -> float:
        return self.step * self.scenario.step_s

    def message(self, rid: str) -> RobotApplicationMessage:
        """What robot ``rid``'s space sends its neighbours now (robot.space.RobotSpace._send)."""
        a = self.agents[rid]
        s = a.settings
        assert a.trajectory is not None
        return RobotApplicationMessage(id=s.id, priority=s.priority, radius=s.radius,
                                       trajectory=a.trajectory.to_list(), seq=self.step,
                                       step=self.step, leaves=a.leaves_at_end,
                                       waiting=a.retry_at is not None)

    def run(self, until_s: float) -> None:
        """Step until every robot arrived or ``until_s`` of emulated time."""
        while self.t < until_s and not self.world.arrived.all():
            self.one_step()

    def one_step(self) -> None:
        w, k, t = self.world, self.step, self.t
        frames = self._sense(t)
        sent: dict[str, list[RobotApplicationMessage]] = {rid: [] for rid in self.agents}
        for i, rid in enumerate(w.ids):
            if not w.present[i]:
                continue
            a = self.agents[rid]
            appeared = a.hardware(HardwareFrame(step=k, t=t, gps=tuple(w.position[i]),
                                                messages=frames[i]))
            for m in self._heard[rid]:
                a.application(m)
            was_arrived = a.arrived
            outcome = a.update(k, t, tuple(w.position[i]))
            if outcome.changed and a.trajectory is not None:
                w.set_trajectory(i, a.trajectory.waypoints)
            if a.trajectory is not None and not was_arrived:
                for peer in a.neighbours:
                    if outcome.changed or peer in appeared:
                        sent[peer].append(self.message(rid))
        self._heard = sent
        collisions, arrivals = w.advance(t, t + self.scenario.step_s)
        self.collisions += [(t, c) for c in collisions]
        for i in arrivals:
            self._news[w.ids[i]].append(MapManagerMessage(type="management", node="robot",
                                                          id=w.ids[i], event="arrived"))
        self.step += 1

    def _sense(self, t: float) -> list[list[MapManagerMessage]]:
        w, obs = self.world, self.world.obstacles
        out: list[list[MapManagerMessage]] = [self._news.pop(rid, []) for rid in w.ids]
        for s in w.sense_obstacles(t):
            shape = obs.shape_json(s.obstacle)
            out[s.robot].append(MapManagerMessage(
                type="detect_obstacle", node="obstacle", id=obs.ids[s.obstacle],
                radius=float(obs.radius[s.obstacle]),
                trajectory=obs.trajectory(s.obstacle, t, self.scenario.time_limit_s),
                shape=None if shape is None else ShapeMessage(**shape)))
        n = len(w.ids)
        every_pair = [(w.ids[a], w.ids[b]) for a in range(n) for b in range(n) if a != b]
        appeared, gone = w.neighbourhood(every_pair)
        for a, b in appeared:
            out[a].append(MapManagerMessage(type="detect_neighbourhood", node="robot",
                                            id=w.ids[b], ip="10.0.0.1"))
        for a, b in gone:
            out[a].append(MapManagerMessage(type="disappear_neighbourhood", node="robot",
                                            id=w.ids[b]))
        return out
