"""A robot written against the SDK (docs/sdk.md): straight to its goal at full speed.

It plans once, tells its neighbours its trajectory when they appear and every few steps after
(a datagram the emulated WLAN loses is repaired), and never gives way: the project's robots of
lower priority plan round it, as the thesis' robots plan round a higher priority's trajectory.
"""

from __future__ import annotations

import math

from runespace.sdk import Robot, Step, run

REFRESH_STEPS = 4  # tell every neighbour again this often


class StraightRobot(Robot):
    def initialize(self) -> None:
        self.plan: list[list[float]] | None = None

    def iteration(self, step: Step) -> list[list[float]] | None:
        new = [m.id for m in step.messages if m.type == "detect_neighbourhood"]
        planned_now = self.plan is None
        if self.plan is None:
            (x, y), goal = step.gps, self.settings.destination
            arrive = step.t + math.dist((x, y), goal) / self.settings.max_velocity
            self.plan = [[step.t, x, y], [arrive, *goal]]
        if not self.arrived:
            self.state = "moving"
            if planned_now or step.k % REFRESH_STEPS == 0:
                self.tell(self.plan)  # every neighbour
            elif new:
                self.tell(self.plan, to=new)
        return self.plan if planned_now else None

    def finalize(self, why: str) -> None:
        self.log.write("finalized", why=why, arrived=self.arrived)


if __name__ == "__main__":
    run(StraightRobot())
