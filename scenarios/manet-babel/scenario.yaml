# Routing over relays (docs/manet.md): the thesis' chapter 8.1 next step. rb01-rb04 stand in a
# line 11 m apart (indoor: range about 18.3 m, so each hears only the next); rb05 starts beyond
# rb04, 44 m from rb01, and drives along the line to rb01. Every robot runs babeld, and rb01
# and rb05 probe each other once a step: the probes first take four hops (rb05, rb04, rb03,
# rb02, rb01), then fewer as rb05 comes near and passes rb01, as babel's routes re-form.
name: manet-babel
description: Five Babel routers in a line; one drives along it (hops 4 → 1)
environment:
  preset: indoor        # α 5.6, σ 2.0; connection range ≈ 18.3 m (Table 6.2)
robot_defaults:
  radius: 1.0
  max_velocity: 0.5
step_ms: 250
time_limit_s: 120
mode: realtime          # babel's hellos and timeouts are in real time
on_arrival: stay        # a router that has arrived keeps relaying
robots:
  - {id: rb01, priority: 1, source: [0.0, 0.0], destination: [0.0, 1.0]}
  - {id: rb02, priority: 2, source: [11.0, 0.0], destination: [11.0, 1.0]}
  - {id: rb03, priority: 3, source: [22.0, 0.0], destination: [22.0, 1.0]}
  - {id: rb04, priority: 4, source: [33.0, 0.0], destination: [33.0, 1.0]}
  - {id: rb05, priority: 5, source: [44.0, 6.0], destination: [-4.0, 6.0], max_velocity: 1.0}
network:
  medium: per_receiver  # every frame per receiver and per hop, shaped on the bridge
  forwarding: ["rb*"]   # IP forwarding and CAP_NET_ADMIN in their own namespaces
  routing: babel
  flows:
    - {from: rb05, to: rb01}
    - {from: rb01, to: rb05}
