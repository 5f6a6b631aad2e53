# Scenario 3 of the thesis (section 6.1.3, Table 6.6, Figure 6.1): ten robots and six obstacles,
# coordinate by coordinate. This variant runs Algorithm 2 (Connection2), as in Figure 6.5. The priority rises with the robot's id (section 6.2.2):
# rb10 has the highest and goes straight; the others avoid it.
#
# As in the thesis, rb07 and rb08 share the destination (30, 15), and most destinations are
# another robot's source. With on_arrival: leave an arrived robot leaves the field as if docked,
# so it never blocks a later arrival; set on_arrival: stay to keep arrived robots in place.
#
# Environment: the thesis does not say which environment each scenario used. The small
# scenarios 1-3 (fields of at most 45 m) use "indoor"; the large ones 4-5 use "outdoor".
name: scenario3-alg2
description: Ten robots and six obstacles (thesis Table 6.6), planner algorithm 2
environment:
  preset: indoor        # α 5.6, σ 2.0 (Table 6.1); connection range ≈ 18.3 m (Table 6.2)
robot_defaults:         # Table 6.3
  radius: 1.0
  max_velocity: 0.5
sensors:
  visual_range: 10.0
planner:
  algorithm: 2
step_ms: 250
time_limit_s: 400       # the longest straight path is 47.4 m: 95 s at 0.5 m/s
mode: realtime
on_arrival: leave
robots:
  - {id: rb01, priority: 1,  source: [0.0, 30.0],  destination: [15.0, 0.0]}
  - {id: rb02, priority: 2,  source: [15.0, 30.0], destination: [0.0, 15.0]}
  - {id: rb03, priority: 3,  source: [30.0, 30.0], destination: [45.0, 0.0]}
  - {id: rb04, priority: 4,  source: [0.0, 15.0],  destination: [30.0, 0.0]}
  - {id: rb05, priority: 5,  source: [15.0, 15.0], destination: [0.0, 30.0]}
  - {id: rb06, priority: 6,  source: [30.0, 15.0], destination: [0.0, 0.0]}
  - {id: rb07, priority: 7,  source: [0.0, 0.0],   destination: [30.0, 15.0]}
  - {id: rb08, priority: 8,  source: [15.0, 0.0],  destination: [30.0, 15.0]}
  - {id: rb09, priority: 9,  source: [30.0, 0.0],  destination: [30.0, 30.0]}
  - {id: rb10, priority: 10, source: [45.0, 0.0],  destination: [15.0, 30.0]}
obstacles:
  - {id: obs01, radius: 1.0, position: [10.0, 10.0]}
  - {id: obs02, radius: 1.0, position: [10.0, 20.0]}
  - {id: obs03, radius: 1.0, position: [20.0, 10.0]}
  - {id: obs04, radius: 1.0, position: [20.0, 20.0]}
  - {id: obs05, radius: 1.0, position: [40.0, 10.0]}
  - {id: obs06, radius: 1.0, position: [40.0, 20.0]}
