# iperf3 between two free-running spaces (docs/spaces.md, "Free-running spaces"): unmodified
# Debian iperf3 in the free-tools image, no testbed code in either container. "base" stands at
# the origin and sends 4 Mbit/s of UDP to "rover", which runs the server: it starts 2 m away,
# waits 5 s, drives off along x at 1 m/s, slows to 0.2 m/s from 14.5 m to 19 m (where the
# link fades: indoor's range is about 18.3 m) and goes on to 22 m at 0.5 m/s. The model's bandwidth falls
# from about 6 Mbit/s below what is offered, then its loss rises to 1: the server's per-second
# report (rate, loss) follows, and the results put the two side by side (iperf3.png).
#
# σ is 0 here so the curve is the path loss's alone (set sigma: 2.0 for indoor's shadowing).
name: free-iperf3
description: iperf3 UDP between two free-running spaces moving apart (rate and loss vs ΔQ)
environment:
  preset: indoor
  sigma: 0.0
robot_defaults:
  radius: 0.5
  max_velocity: 0.5
step_ms: 500
time_limit_s: 52
mode: realtime          # free-running spaces keep real time
robots:
  - id: base
    source: [0.0, 0.0]
    free:
      waypoints: [[0.0, 0.0]]
      speed: 0.1
      # the server's name on the experiment network is its space's; retried until it listens
      command: [retry.sh, iperf3, --client, rover, --udp, --bitrate, 4M, --length, "1000",
                --time, "48", --interval, "1", --forceflush]
  - id: rover
    source: [2.0, 0.0]
    free:
      waypoints: [[14.5, 0.0, 1.0], [19.0, 0.0, 0.2], [22.0, 0.0, 0.5]]
      start_s: 5.0
      command: ["iperf3", "--server", "--interval", "1", "--forceflush"]
