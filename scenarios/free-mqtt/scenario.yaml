# MQTT over the emulated WLAN (docs/spaces.md, "Free-running spaces"): unmodified Debian
# mosquitto and paho-mqtt in the free-tools image. "base" runs the broker and a subscriber;
# three robots drive out from it along three headings, past indoor's range (about 18.3 m), and
# back, publishing their state (QoS 0, twice a second) from where the Map Manager says they are.
# Near the base every message arrives; past the range none does, and the client reconnects
# when its robot comes back. The results count what the base received against each robot's
# distance when it sent (mqtt.png). Two of the thesis' robots cross the field meanwhile,
# stepped in the barrier as ever: they see the free-running ones and steer round them.
name: free-mqtt
description: Robots publishing state over MQTT to a base station; delivery against distance
environment:
  preset: indoor        # α 5.6, σ 2.0 (Table 6.1); connection range ≈ 18.3 m
robot_defaults:
  radius: 0.5
  max_velocity: 1.0
sensors:
  visual_range: 8.0
step_ms: 250
time_limit_s: 55
mode: realtime          # free-running spaces keep real time
on_arrival: stay
robots:
  - id: base
    source: [0.0, 0.0]
    free: {waypoints: [[0.0, 0.0]], speed: 0.1, command: [broker.sh]}
  - id: pub1
    source: [3.0, 0.0]
    free: {waypoints: [[28.0, 0.0], [3.0, 0.0]], speed: 1.2, start_s: 3.0,
           command: [publish_state.py], environment: {PUBLISH_EVERY_S: "0.5"}}
  - id: pub2
    source: [0.0, 3.0]
    free: {waypoints: [[0.0, 28.0], [0.0, 3.0]], speed: 1.2, start_s: 3.0,
           command: [publish_state.py], environment: {PUBLISH_EVERY_S: "0.5"}}
  - id: pub3
    source: [-3.0, 0.0]
    free: {waypoints: [[-28.0, 0.0], [-3.0, 0.0]], speed: 1.2, start_s: 3.0,
           command: [publish_state.py], environment: {PUBLISH_EVERY_S: "0.5"}}
  - {id: rb01, priority: 1, source: [-12.0, 12.0], destination: [12.0, -12.0]}
  - {id: rb02, priority: 2, source: [12.0, 12.0], destination: [-12.0, -12.0]}
