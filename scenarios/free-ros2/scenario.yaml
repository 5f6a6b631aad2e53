# ROS 2 over the emulated WLAN (docs/spaces.md, "Free-running spaces"): unmodified rclpy nodes
# on Fast DDS, ROS 2's own wheels from the package index (examples/ros2). "base" subscribes to
# /robot_state; two robots drive out from it along two headings, past indoor's range (about
# 18.3 m), and back, publishing where they are (best effort, twice a second). DDS finds its
# peers by multicast, which only the per-receiver medium carries (docs/manet.md): each robot's
# discovery and data reach the base with that pair's ΔQ, and nothing past the range. The
# results count what the base received against each robot's distance when it sent
# (delivery.png), as for the MQTT example.
name: free-ros2
description: ROS 2 nodes (rclpy, Fast DDS) publishing state to a base; delivery against distance
environment:
  preset: indoor        # α 5.6, σ 2.0 (Table 6.1); connection range ≈ 18.3 m
robot_defaults:
  radius: 0.5
  max_velocity: 1.0
step_ms: 250
time_limit_s: 55
mode: realtime          # free-running spaces keep real time
network:
  medium: per_receiver  # multicast (DDS discovery) per receiver and per hop
robots:
  - id: base
    source: [0.0, 0.0]
    free: {waypoints: [[0.0, 0.0]], speed: 0.1, command: [ros_state.py, base]}
  - id: ros1
    source: [3.0, 0.0]
    free: {waypoints: [[28.0, 0.0], [3.0, 0.0]], speed: 1.2, start_s: 8.0,
           command: [ros_state.py, robot]}
  - id: ros2
    source: [0.0, 3.0]
    free: {waypoints: [[0.0, 28.0], [0.0, 3.0]], speed: 1.2, start_s: 8.0,
           command: [ros_state.py, robot]}
