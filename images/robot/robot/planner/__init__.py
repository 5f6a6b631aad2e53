"""robot.planner: the motion planner of the thesis' chapter 3 (section 3.2).

One expansive tree in configuration-time space (x, y, t) grown from the robot's position;
*Algorithm 1* (Connection1) or *Algorithm 2* (Connection2); prioritized planning by treating the
trajectories of higher-priority robots as moving obstacles. Trajectories (timed waypoints, the
common currency of robots and results) and the path metrics are :mod:`runespace`'s. Modules:

* ``collision`` — exact closed-form checks for discs, ``trajectory_collides`` for replanning;
* ``fcl_obstacles`` — boxes and polygons (convex or concave) through python-fcl;
* ``roadmap`` / ``expansive`` — the milestones and the planner itself (``plan``);
* ``evasion`` — where to wait when no path is found (aside, if a higher-priority robot comes);
* ``problem`` — the JSON problem schema and ``rune plan``.
"""

from robot.planner.collision import CollisionWorld, Disc, MovingDisc, trajectory_collides
from robot.planner.expansive import PlannerParams, PlanningProblem, PlanResult, plan, shortcut
from robot.planner.fcl_obstacles import BoxObstacle, PolygonObstacle

__all__ = [
    "BoxObstacle",
    "CollisionWorld",
    "Disc",
    "MovingDisc",
    "PlanResult",
    "PlannerParams",
    "PlanningProblem",
    "PolygonObstacle",
    "plan",
    "shortcut",
    "trajectory_collides",
]
