# Scenario 2's layout (thesis section 6.1.3, Table 6.5), unchanged: two robots whose initial
# trajectories cross head-on. rb02 is the SDK's example robot (experiment.rune), which never
# gives way; rb01 has the lower priority, so it re-plans and avoids rb02.
#
# Environment: the thesis does not say which environment each scenario used. The small
# scenarios 1-3 (fields of at most 45 m) use "indoor"; the large ones 4-5 use "outdoor".
name: straight-robot
description: Scenario 2's layout with the SDK's example robot as rb02
environment:
  preset: indoor        # α 5.6, σ 2.0 (Table 6.1); connection range ≈ 18.3 m (Table 6.2)
robot_defaults:         # Table 6.3
  radius: 1.0
  max_velocity: 0.5
sensors:
  visual_range: 10.0
step_ms: 250
time_limit_s: 300
mode: realtime
on_arrival: leave
robots:
  - {id: rb01, priority: 1, source: [-20.0, 20.0], destination: [20.0, -20.0]}
  - {id: rb02, priority: 2, source: [20.0, -20.0], destination: [-20.0, 20.0]}
