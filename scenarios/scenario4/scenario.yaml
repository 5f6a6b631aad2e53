# Scenario 4 (thesis section 6.1.3, Table 6.7): 50 robots and 20 obstacles placed at
# random in a 100 m range; robot radius 1.0 m, obstacle radius random in [1, 2] m (section 6.2.3).
# The thesis' own run of this scenario had 55 robots: see scenario4-55.
#
# Placement is drawn from the fixed seed below, so this file names one concrete layout: the
# square [-50, 50]² m, sources apart from each other and destinations apart from each
# other by two radii plus the margin, every source and destination clear of every obstacle.
# min_travel (the project's choice; the thesis does not say) makes every robot cross a fair
# part of the field. Generated robots are rb01 … (rb001 … from 100 robots on); the priority
# rises with the id, as in scenario 3.
#
# Environment: the thesis does not say which environment each scenario used. The large
# scenarios 4-5 (fields of 100 m and 200 m) use "outdoor"; the small ones 1-3 use "indoor".
name: scenario4
description: 50 robots and 20 obstacles at random in a 100 m range (thesis Table 6.7)
environment:
  preset: outdoor       # α 3.32, σ 2.0 (Table 6.1); connection range ≈ 100 m (Table 6.2)
robot_defaults:         # Table 6.3
  radius: 1.0
  max_velocity: 0.5
sensors:
  visual_range: 10.0
random:
  robots: 50
  obstacles: 20
  range: 100.0
  obstacle_radius: [1.0, 2.0]
  seed: 4
  margin: 0.5
  min_travel: 30.0
step_ms: 250
time_limit_s: 800
mode: realtime
on_arrival: leave
