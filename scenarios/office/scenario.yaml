# An office floor (issue 10): a corridor with four rooms on each side, walls and desks as boxes,
# an L-shaped counter as a concave polygon and a pillar as an octagon. Ten robots cross from a
# room on one side to a room on the other, through the doorways and the corridor.
#
#   y 26 +---------+---------+---------+---------+
#        |   N1    |   N2    |   N3    |   N4    |     doorways 3 m wide, centred on each room;
#     16 +--  ---+-+-- ' --+-+--   --+-+--   --+-+     N2's is 2.4 m: one robot at a time
#        |             corridor  (pillar)        |     (robots are 2 m wide), and rb02 leaves
#     10 +--  ---+-+--   --+-+--   --+-+--   --+-+     N2 through it while rb03 comes in.
#        |   S1    |   S2    |   S3    |   S4    |
#      0 +---------+---------+---------+---------+
#        x 0       10        20        30        40
#
# Walls are 0.2 m thick. Robots are the thesis' (Table 6.3: radius 1 m, 0.5 m/s, visual sensor
# 10 m); the higher the id, the higher the priority, as in scenario 3.
name: office
description: Office floor, corridor and eight rooms; ten robots cross through the doorways
environment:
  preset: indoor          # α 5.6, σ 2.0; range ≈ 18.3 m
robot_defaults:
  radius: 1.0
  max_velocity: 0.5
sensors:
  visual_range: 10.0
planner:
  algorithm: 2
step_ms: 250
time_limit_s: 400
mode: realtime
on_arrival: leave
robots:                   # each from a room on one side to a room on the other
  - {id: rb01, priority: 1,  source: [2.5, 2.5],   destination: [27.5, 23.5]}  # S1 → N3
  - {id: rb02, priority: 2,  source: [12.5, 23.5], destination: [37.5, 2.5]}   # N2 → S4
  - {id: rb03, priority: 3,  source: [18.0, 6.5],  destination: [18.0, 19.5]}  # S2 → N2
  - {id: rb04, priority: 4,  source: [2.0, 19.5],  destination: [22.5, 2.5]}   # N1 → S3
  - {id: rb05, priority: 5,  source: [28.0, 6.5],  destination: [7.5, 23.5]}   # S3 → N1
  - {id: rb06, priority: 6,  source: [32.0, 19.5], destination: [8.0, 6.5]}    # N4 → S1
  - {id: rb07, priority: 7,  source: [32.0, 6.5],  destination: [22.0, 19.5]}  # S4 → N3
  - {id: rb08, priority: 8,  source: [22.5, 23.5], destination: [12.5, 2.5]}   # N3 → S2
  - {id: rb09, priority: 9,  source: [22.0, 6.5],  destination: [37.5, 23.5]}  # S3 → N4
  - {id: rb10, priority: 10, source: [38.0, 19.5], destination: [17.5, 2.5]}   # N4 → S2
obstacles:
  # outer walls
  - {id: wall_s, shape: box, position: [20.0, 0.0],  width: 40.2, height: 0.2}
  - {id: wall_n, shape: box, position: [20.0, 26.0], width: 40.2, height: 0.2}
  - {id: wall_w, shape: box, position: [0.0, 13.0],  width: 0.2,  height: 26.2}
  - {id: wall_e, shape: box, position: [40.0, 13.0], width: 0.2,  height: 26.2}
  # walls between the rooms
  - {id: wall_s1, shape: box, position: [10.0, 5.0],  width: 0.2, height: 10.0}
  - {id: wall_s2, shape: box, position: [20.0, 5.0],  width: 0.2, height: 10.0}
  - {id: wall_s3, shape: box, position: [30.0, 5.0],  width: 0.2, height: 10.0}
  - {id: wall_n1, shape: box, position: [10.0, 21.0], width: 0.2, height: 10.0}
  - {id: wall_n2, shape: box, position: [20.0, 21.0], width: 0.2, height: 10.0}
  - {id: wall_n3, shape: box, position: [30.0, 21.0], width: 0.2, height: 10.0}
  # the corridor's south wall (y = 10), doorways at x 3.5-6.5, 13.5-16.5, 23.5-26.5, 33.5-36.5
  - {id: wall_cs1, shape: box, position: [1.75, 10.0],  width: 3.5, height: 0.2}
  - {id: wall_cs2, shape: box, position: [10.0, 10.0],  width: 7.0, height: 0.2}
  - {id: wall_cs3, shape: box, position: [20.0, 10.0],  width: 7.0, height: 0.2}
  - {id: wall_cs4, shape: box, position: [30.0, 10.0],  width: 7.0, height: 0.2}
  - {id: wall_cs5, shape: box, position: [38.25, 10.0], width: 3.5, height: 0.2}
  # the corridor's north wall (y = 16); N2's doorway is the narrow one, x 13.8-16.2
  - {id: wall_cn1, shape: box, position: [1.75, 16.0],  width: 3.5, height: 0.2}
  - {id: wall_cn2, shape: box, position: [10.15, 16.0], width: 7.3, height: 0.2}
  - {id: wall_cn3, shape: box, position: [19.85, 16.0], width: 7.3, height: 0.2}
  - {id: wall_cn4, shape: box, position: [30.0, 16.0],  width: 7.0, height: 0.2}
  - {id: wall_cn5, shape: box, position: [38.25, 16.0], width: 3.5, height: 0.2}
  # desks, against the back walls
  - {id: desk_s1, shape: box, position: [5.0, 1.0],   width: 3.0, height: 1.0}
  - {id: desk_s2, shape: box, position: [15.0, 1.0],  width: 2.0, height: 1.0}
  - {id: desk_s3, shape: box, position: [25.0, 2.0],  width: 2.0, height: 1.0, angle_deg: 30}
  - {id: desk_s4, shape: box, position: [38.8, 6.5],  width: 1.0, height: 3.0}
  - {id: desk_n2, shape: box, position: [15.0, 24.8], width: 2.0, height: 1.0}
  - {id: desk_n3, shape: box, position: [25.0, 24.8], width: 2.0, height: 1.0}
  - {id: desk_n4, shape: box, position: [35.0, 24.5], width: 2.0, height: 1.0, angle_deg: 45}
  # an L-shaped counter in N1's corner (concave) and a pillar in the corridor (octagon)
  - id: counter_n1
    shape: polygon
    points: [[0.5, 23.5], [4.0, 23.5], [4.0, 24.3], [1.3, 24.3], [1.3, 25.8], [0.5, 25.8]]
  - id: pillar
    shape: polygon
    points: [[20.6, 13.0], [20.42, 13.42], [20.0, 13.6], [19.58, 13.42], [19.4, 13.0],
             [19.58, 12.58], [20.0, 12.4], [20.42, 12.58]]
