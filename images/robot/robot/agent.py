"""A robot's mind, without sockets: what it knows, and when it plans again (Figure 5.3).

Each step the robot (1) takes in the Map Manager's hardware messages and its neighbours'
application messages ("check updates of environment"), (2) plans again if its trajectory now
collides with a known obstacle or with the trajectory of a higher-priority neighbour, or if it
has none yet ("planning", section 3.2.4's prioritized planning: lower priority gives way), and
(3) keeps the result ("update myself"). When the planner finds no path, the robot waits and tries
again after ``retry_steps`` steps, as the thesis' robots "wait constant time and keep on
re-planning"; it waits where it stands, or, if a higher-priority robot is coming through, as far
along its trajectory as is safe or a step aside (:mod:`robot.planner.evasion`), and says that it
waits: a robot that cannot give way is kept clear of by every robot, whatever its priority. A new
plan keeps clear of lower-priority neighbours close by for :data:`REACTION_S`, until they can
have heard of it.

Two robots that wait can each stand in the other's only way (the office: rb04 waiting in a
doorway, rb10 waiting in front of it to go through), and if each kept clear of the other for good
neither would ever move. So priority breaks the tie: a robot that already waits keeps clear of a
lower-priority robot that waits only for :data:`STAND_CLEAR_S` more (:attr:`Agent.overridden`),
the time that robot's own retries and evasion need to hear the plan and give way, as lower
priorities do.

What a robot knows of another robot lives only while that robot is its neighbour: on
disappear-neighbourhood the robot forgets it (it no longer hears it, so the knowledge is stale).
Obstacles, once seen, are remembered. The network side (:mod:`runespace.network`) and the loop
(:mod:`robot.__main__`) are kept out, so this is tested as a pure object.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from robot.planner import (
    CollisionWorld,
    Disc,
    MovingDisc,
    PlannerParams,
    PlanningProblem,
    PlanResult,
    plan,
    trajectory_collides,
)
from robot.planner.evasion import STAND_CLEAR_S, waiting_place
from runespace import shapes
from runespace.messages import HardwareFrame, RobotApplicationMessage, Settings
from runespace.trajectory import Trajectory

Planner = Callable[[PlanningProblem, np.random.Generator], PlanResult]

#: How long a lower-priority neighbour goes on along the plan it has after ours changed: it hears
#: the new plan a step later (a refresh later, if the datagram was lost) and acts on it then. A
#: new plan keeps clear of it for that long; after that, giving way is its job (the office: a
#: robot that learnt of a desk turned back into the lower-priority robot following it).
REACTION_S = 1.0


def plan_on_own_cpu(problem: PlanningProblem, rng: np.random.Generator) -> PlanResult:
    """The planner with its budget ``t`` counted in this robot's CPU time, not wall time.

    The thesis ran one robot per PC; here a hundred robots share two cores, and a wall-clock
    budget would shrink with the load (at scenario 5's first step every robot plans at once and
    a 0.2 s wall budget buys a few milliseconds of CPU: no path). CPU time gives each robot the
    computer the thesis gave it; the step then takes longer, which the master counts.
    """
    return plan(problem, rng, clock=time.thread_time)


@dataclass(frozen=True)
class Known:
    """Another body as the robot knows it: size, plan, (robots) priority, and (an obstacle that
    is not a disc) its shape."""

    radius: float
    trajectory: Trajectory
    priority: int | None = None
    seq: int = -1
    leaves: bool = False  # gone after the last waypoint (arrived and left the field)
    shape: shapes.Box | shapes.Polygon | None = None
    wire: list | None = None  # the waypoints as a neighbour sent them (to tell a refresh)
    waiting: bool = False  # (robots) it found no path and waits: it cannot give way

    def same_plan(self, msg: RobotApplicationMessage) -> bool:
        """The message repeats what is known (neighbours resend their plan every few steps)."""
        return (self.wire == msg.trajectory and self.radius == msg.radius
                and self.priority == msg.priority and self.leaves == msg.leaves
                and self.waiting == msg.waiting)


@dataclass
class Outcome:
    """What one step's update did."""

    changed: bool = False
    planned: bool = False
    plan_ms: float | None = None
    found: bool | None = None
    reason: str = ""


@dataclass
class Agent:
    settings: Settings
    params: PlannerParams
    rng: np.random.Generator
    leave_on_arrival: bool = True
    retry_steps: int = 4
    planner: Planner = plan_on_own_cpu
    clock: Callable[[], float] = time.perf_counter
    trajectory: Trajectory | None = None
    state: str = "idle"
    arrived: bool = False
    neighbours: dict[str, str] = field(default_factory=dict)  # id → experiment ip
    obstacles: dict[str, Known] = field(default_factory=dict)
    robots: dict[str, Known] = field(default_factory=dict)
    retry_at: int | None = None
    #: What was learnt since the trajectory was last checked: robot ids (a higher-priority plan,
    #: or a robot that became a neighbour) and obstacle ids. Only these are checked again.
    news_robots: set[str] = field(default_factory=set)
    news_obstacles: set[str] = field(default_factory=set)
    #: Lower-priority robots that wait, kept clear of until a time and not for good (see the
    #: module's docstring): id → (their waiting plan as they sent it, until when). An entry holds
    #: while that robot says nothing new.
    overridden: dict[str, tuple[list | None, float]] = field(default_factory=dict)

    @property
    def stale(self) -> bool:
        """Knowledge changed since the trajectory was last checked."""
        return bool(self.news_robots or self.news_obstacles)

    # -- check updates of environment ------------------------------------------------------
    def hardware(self, frame: HardwareFrame) -> list[str]:
        """Take in one step's hardware messages; returns the neighbours that appeared."""
        appeared = []
        for m in frame.messages:
            if m.type == "detect_neighbourhood" and m.id != self.settings.id:
                if m.id not in self.neighbours:
                    appeared.append(m.id)
                    self.news_robots.add(m.id)  # a plan heard before it was a neighbour counts now
                self.neighbours[m.id] = str(m.ip)
            elif m.type == "disappear_neighbourhood":
                self.neighbours.pop(m.id, None)
                self.robots.pop(m.id, None)
            elif m.type == "detect_obstacle" and m.trajectory and m.radius:
                body = None
                if m.shape is not None:
                    position = m.trajectory[0][1:]
                    body = shapes.shape_from_json(position, m.shape.model_dump())
                self.obstacles[m.id] = Known(m.radius, Trajectory(m.trajectory), shape=body)
                self.news_obstacles.add(m.id)
            elif m.type == "management" and m.event == "arrived" and m.id == self.settings.id:
                self.arrived = True
        return appeared

    def application(self, msg: RobotApplicationMessage) -> bool:
        """A neighbour's trajectory; False (ignored) for our own or an older one."""
        if msg.id == self.settings.id:
            return False
        old = self.robots.get(msg.id)
        if old is not None and msg.seq <= old.seq:
            return False
        if old is not None and old.same_plan(msg):  # a refresh: nothing to check again
            self.robots[msg.id] = dataclasses.replace(old, seq=msg.seq)
            return True
        self.robots[msg.id] = Known(msg.radius, Trajectory(msg.trajectory), msg.priority, msg.seq,
                                    msg.leaves, wire=msg.trajectory, waiting=msg.waiting)
        if msg.priority > self.settings.priority or msg.waiting:
            self.news_robots.add(msg.id)
        return True

    # -- planning ---------------------------------------------------------------------------
    def _ranked(self, higher: bool) -> list[tuple[str, Known]]:
        """Neighbours whose plan and priority are known, above (or below) this robot's."""
        mine = self.settings.priority
        return [(rid, k) for rid, k in self.robots.items() if rid in self.neighbours
                and k.priority is not None and (k.priority > mine if higher else k.priority < mine)]

    def higher_priority(self) -> list[tuple[str, Known]]:
        return self._ranked(higher=True)

    def waiting_lower(self) -> list[tuple[str, Known]]:
        """Lower-priority neighbours that found no path: they cannot give way, so they are
        kept clear of where they wait until they send a new plan (the office: a robot turned
        back into one that had just failed to plan and stood in the corridor)."""
        return [(rid, k) for rid, k in self._ranked(higher=False) if k.waiting]

    def _avoid(self, robots: set[str] | None = None, obstacles: set[str] | None = None
               ) -> tuple[list[Disc], list[MovingDisc], list[shapes.Box | shapes.Polygon]]:
        """What to keep clear of: every known body, or (given ids) only those."""
        static, moving, bodies = [], [], []
        for oid, o in self.obstacles.items():
            if obstacles is not None and oid not in obstacles:
                continue
            if o.shape is not None:
                bodies.append(o.shape)
            elif len(o.trajectory) == 1:
                x, y = o.trajectory.points[0]
                static.append(Disc(float(x), float(y), o.radius))
            else:
                moving.append(MovingDisc(o.radius, o.trajectory))
        moving += [MovingDisc(k.radius, k.trajectory, leaves_on_arrival=k.leaves)
                   for rid, k in self.higher_priority() if robots is None or rid in robots]
        for rid, k in self.waiting_lower():
            if robots is not None and rid not in robots:
                continue
            until = self._overridden_until(rid, k)
            if until is None:  # it stays there until it says otherwise
                moving.append(MovingDisc(k.radius, k.trajectory))
            else:
                moving.append(MovingDisc(k.radius, _until(k.trajectory, until),
                                         leaves_on_arrival=True))
        return static, moving, bodies

    def _overridden_until(self, rid: str, known: Known) -> float | None:
        entry = self.overridden.get(rid)
        return entry[1] if entry is not None and entry[0] == known.wire else None

    def _override_waits(self, t: float) -> None:
        """Already waiting: keep clear of the lower priorities that wait only until
        t + STAND_CLEAR_S (the ones already overridden keep their time)."""
        self.overridden = {rid: e for rid, e in self.overridden.items()
                           if rid in self.robots and self.robots[rid].wire == e[0]}
        for rid, k in self.waiting_lower():
            self.overridden.setdefault(rid, (k.wire, t + STAND_CLEAR_S))

    @property
    def _hold(self) -> float | None:
        """How long a planned path's end must stay clear: not at all if the robot leaves there."""
        return 0.0 if self.leave_on_arrival else None

    @property
    def _hold_checked(self) -> float | None:
        """How long the current trajectory's end must stay clear: as planned, or at a waiting
        place as long as it was chosen for (the robot re-plans before that)."""
        if self.leaves_at_end:
            return 0.0
        return STAND_CLEAR_S if self.retry_at is not None else None

    def collides(self, t: float) -> bool:
        """Does the trajectory from ``t`` on hit what the robot learnt since it was last checked?
        A trajectory free from t_k on of everything else is free from t_{k+1} on, too; so only
        the news is checked (in the dense part of scenario 5 a robot has 30 neighbours and
        hears a changed plan from one of them at a time)."""
        robots, obstacles = self.news_robots, self.news_obstacles
        self.news_robots, self.news_obstacles = set(), set()
        if self.trajectory is None:
            return False
        static, moving, bodies = self._avoid(robots, obstacles)
        if not static and not moving and not bodies:
            return False
        return trajectory_collides(self.trajectory, static, moving, self.settings.radius,
                                   shapes=bodies, since=t, hold_after_arrival=self._hold_checked)

    def update(self, step: int, t: float, position: tuple[float, float]) -> Outcome:
        """Plan if needed; the robot's state for this step is in ``self.state``."""
        if self.arrived:
            self.state = "arrived"
            return Outcome()
        waiting_over = self.retry_at is not None and step >= self.retry_at
        if self.trajectory is None or waiting_over or (self.stale and self.collides(t)):
            return self._plan(step, t, position)
        self.state = "waiting" if self.retry_at is not None else (
            "moving" if self._moves_after(t) else "idle")
        return Outcome()

    def _yielding(self, t: float, position: tuple[float, float]) -> list[MovingDisc]:
        """Lower-priority neighbours that could be hit within REACTION_S (both at this robot's
        top speed), as they go on along their plans until then; one already touching is left
        out (no plan could avoid it)."""
        s, out = self.settings, []
        for _, k in self._ranked(higher=False):
            if k.waiting:  # kept clear of anyway
                continue
            until = t + REACTION_S
            if k.leaves:  # it arrives and leaves the field before that
                until = min(until, k.trajectory.end_time)
            reach = k.radius + s.radius
            gap = float(np.hypot(*(k.trajectory.position_at(t) - np.asarray(position))))
            if until > t and reach < gap <= reach + 2 * s.max_velocity * REACTION_S:
                out.append(MovingDisc(k.radius, k.trajectory.cut(t, until),
                                      leaves_on_arrival=True))
        return out

    def _plan(self, step: int, t: float, position: tuple[float, float]) -> Outcome:
        if self.retry_at is not None:
            self._override_waits(t)
        static, moving, bodies = self._avoid()
        moving += self._yielding(t, position)
        s = self.settings
        problem = PlanningProblem(source=position, destination=s.destination, radius=s.radius,
                                  vmax=s.max_velocity, t0=t, static=static, moving=moving,
                                  shapes=bodies, hold_after_arrival=self._hold,
                                  params=self.params)
        started = self.clock()
        self.news_robots.clear()  # a found path avoids all that is known now; a wait is retried
        self.news_obstacles.clear()
        result = self.planner(problem, self.rng)
        plan_ms = (self.clock() - started) * 1000.0  # wall time; the budget is CPU time
        if result.found and result.trajectory is not None:
            self.trajectory, self.retry_at, self.state = result.trajectory, None, "planning"
            return Outcome(True, True, plan_ms, True)
        world = CollisionWorld(s.radius, static, moving, bodies, self.params.margin)
        wait = waiting_place(world, position, t, s.max_velocity, s.destination, self.trajectory)
        before, self.trajectory = self.trajectory, wait.trajectory
        self.retry_at, self.state = step + self.retry_steps, "waiting"
        still = (not wait.moved and before is not None and len(before) == 1
                 and np.allclose(before.points[0], position))
        reason = result.reason if wait.how == "in place" else f"{result.reason}; waits {wait.how}"
        return Outcome(not still, True, plan_ms, False, reason)

    @property
    def leaves_at_end(self) -> bool:
        """The trajectory ends at the destination and the robot then leaves the field."""
        if not self.leave_on_arrival or self.trajectory is None:
            return False
        (x, y), (dx, dy) = self.trajectory.points[-1].tolist(), self.settings.destination
        return abs(x - dx) <= 1e-8 + 1e-5 * abs(dx) and abs(y - dy) <= 1e-8 + 1e-5 * abs(dy)

    def _moves_after(self, t: float) -> bool:
        assert self.trajectory is not None
        return self.trajectory.end_time > t and len(self.trajectory) > 1

    def velocity(self, t: float, dt: float) -> tuple[float, float]:
        """Mean velocity over [t, t + dt] along the current trajectory (m/s)."""
        if self.trajectory is None or self.arrived or dt <= 0:
            return (0.0, 0.0)
        (x1, y1), (x0, y0) = self.trajectory.xy_at(t + dt), self.trajectory.xy_at(t)
        return ((x1 - x0) / dt, (y1 - y0) / dt)


def _until(trajectory: Trajectory, until: float) -> Trajectory:
    """``trajectory`` up to ``until``, standing at its end meanwhile if it ends sooner."""
    if until <= trajectory.start_time:
        return Trajectory.stationary(until, *trajectory.xy_at(until))
    if until <= trajectory.end_time:
        return trajectory.cut(trajectory.start_time, until)
    return Trajectory([*trajectory.to_list(), [until, *trajectory.xy_at(until)]])
