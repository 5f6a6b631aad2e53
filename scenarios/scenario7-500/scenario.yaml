# Scenario 7-500 (this project's, for the master's scale benchmark `make bench-master`): scenario
# 5's density, 500 robots and 200 obstacles placed at random in a 447.2 m range (scenario 5 has
# 100 robots and 40 obstacles in 200 m: 2.5 robots and one obstacle per 1,000 m²). Robot radius
# 1.0 m, obstacle radius random in [1, 2] m, as in the thesis' section 6.2.3.
#
# Fast mode: one 2-core host does not keep 500 robots in real time (bench-scale: about 0.8 ms
# of CPU per robot per step, so 400 ms of work in a 250 ms step), so each step lasts as long as
# its slowest space needs, and emulated time is the same as in real time.
#
# Placement is drawn from the fixed seed below, so this file names one concrete layout: the
# square [-223.6, 223.6]² m, sources apart from each other and destinations apart from each
# other by two radii plus the margin, every source and destination clear of every obstacle.
# min_travel is scenario 5's 60 m, so what grows with the field is the number of robots, not
# the length of their trips. Generated robots are rb001 … rb500; the priority rises with the id.
name: scenario7-500
description: 500 robots and 200 obstacles at random in a 447.2 m range (scenario 5's density), fast mode
environment:
  preset: outdoor       # α 3.32, σ 2.0 (Table 6.1); connection range ≈ 100 m (Table 6.2)
robot_defaults:         # Table 6.3
  radius: 1.0
  max_velocity: 0.5
sensors:
  visual_range: 10.0
random:
  robots: 500
  obstacles: 200
  range: 447.2
  obstacle_radius: [1.0, 2.0]
  seed: 7500
  margin: 0.5
  min_travel: 60.0
step_ms: 250
time_limit_s: 1500
mode: fast
on_arrival: leave
