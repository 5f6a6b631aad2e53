# Scenario 1 of the thesis (section 6.1.3, Table 6.4): one robot and one obstacle.
# The robot's initial (straight) trajectory goes through the obstacle; it must detect the
# obstacle with its visual sensor (the thesis saw it re-plan at about (-8, 8)) and go round it.
#
# Environment: the thesis does not say which environment each scenario used. The small
# scenarios 1-3 (fields of at most 45 m) use "indoor"; the large ones 4-5 use "outdoor".
name: scenario1
description: One robot and one obstacle (thesis Table 6.4)
environment:
  preset: indoor        # α 5.6, σ 2.0 (Table 6.1); connection range ≈ 18.3 m (Table 6.2)
robot_defaults:         # Table 6.3
  radius: 1.0           # m
  max_velocity: 0.5     # m/s
sensors:
  visual_range: 10.0    # m (Table 6.3)
step_ms: 250            # Table 6.3
time_limit_s: 300       # 56.6 m at 0.5 m/s takes 113 s
mode: realtime
on_arrival: leave
robots:
  - {id: rb01, priority: 10, source: [-20.0, 20.0], destination: [20.0, -20.0]}
obstacles:
  # The thesis gives the obstacle priority 20, above the robot's: obstacles never give way.
  - {id: obs01, priority: 20, radius: 1.0, position: [0.0, 0.0]}
