# Scenario 6-200 (this project's, for the scaling benchmark `make bench-scale`): scenario 5's
# density, 200 robots and 80 obstacles placed at random in a 283.0 m range (scenario 5 has 100
# robots and 40 obstacles in 200 m: 2.5 robots and one obstacle per 1,000 m²). Robot radius
# 1.0 m, obstacle radius random in [1, 2] m, as in the thesis' section 6.2.3.
#
# Placement is drawn from the fixed seed below, so this file names one concrete layout: the
# square [-141.5, 141.5]² m, sources apart from each other and destinations apart
# from each other by two radii plus the margin, every source and destination clear of every
# obstacle. min_travel is scenario 5's 60 m, so a run lasts about as long as scenario 5's and
# what grows with the field is the number of robots, not the length of their trips.
# Generated robots are rb001 … rb200; the priority rises with the id.
name: scenario6-200
description: 200 robots and 80 obstacles at random in a 283.0 m range (scenario 5's density)
environment:
  preset: outdoor       # α 3.32, σ 2.0 (Table 6.1); connection range ≈ 100 m (Table 6.2)
robot_defaults:         # Table 6.3
  radius: 1.0
  max_velocity: 0.5
sensors:
  visual_range: 10.0
random:
  robots: 200
  obstacles: 80
  range: 283.0
  obstacle_radius: [1.0, 2.0]
  seed: 6200
  margin: 0.5
  min_travel: 60.0
step_ms: 250
time_limit_s: 1500
mode: realtime
on_arrival: leave
