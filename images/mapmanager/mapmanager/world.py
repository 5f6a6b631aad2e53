"""Ground truth: where every robot is at t_k, and who has arrived.

Until robots report planned trajectories (issue 7), each robot follows the straight line from
its source to its destination at its maximum velocity; the Map Manager never moves a robot
faster than that. On arrival a robot leaves the field (``on_arrival: leave``, as if docked) or
stays at its destination (``stay``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class World:
    ids: list[str]
    position: np.ndarray  # (n, 2) m
    destination: np.ndarray  # (n, 2) m
    vmax: np.ndarray  # (n,) m/s
    leave_on_arrival: bool = True
    arrived: np.ndarray = field(init=False)
    velocity: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.arrived = np.zeros(len(self.ids), dtype=bool)
        self.velocity = np.zeros_like(self.position)

    @classmethod
    def from_scenario(cls, scenario: dict) -> World:
        robots = scenario["robots"]
        return cls(ids=[r["id"] for r in robots],
                   position=np.array([r["source"] for r in robots], dtype=float),
                   destination=np.array([r["destination"] for r in robots], dtype=float),
                   vmax=np.array([r["max_velocity"] for r in robots], dtype=float),
                   leave_on_arrival=scenario.get("on_arrival", "leave") == "leave")

    def advance(self, dt: float) -> None:
        """Move every robot for ``dt`` seconds toward its destination, at most at vmax."""
        to_go = self.destination - self.position
        dist = np.linalg.norm(to_go, axis=1)
        step = np.minimum(dist, self.vmax * dt)
        with np.errstate(invalid="ignore", divide="ignore"):
            unit = np.where(dist[:, None] > 0, to_go / dist[:, None], 0.0)
        moving = ~self.arrived
        self.velocity = np.where(moving[:, None], unit * (step / dt)[:, None], 0.0)
        self.position = self.position + np.where(moving[:, None], unit * step[:, None], 0.0)
        self.arrived |= np.linalg.norm(self.destination - self.position, axis=1) < 1e-9

    def present(self) -> dict[str, tuple[float, float]]:
        """Positions of the robots still in the field."""
        return {i: (float(p[0]), float(p[1])) for i, p, a in
                zip(self.ids, self.position, self.arrived, strict=True)
                if not (a and self.leave_on_arrival)}
