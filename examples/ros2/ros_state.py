#!/usr/bin/env python3
"""Robots publishing their state to a base station over ROS 2 (rclpy, Fast DDS, std_msgs):
what the MQTT example does (examples/free-tools/publish_state.py), with DDS discovery over the
emulated WLAN's multicast instead of a broker.

``ros_state.py base``: subscribes to ``/robot_state`` and prints each message as
``robots/<id> <json>``. ``ros_state.py robot``: publishes ``{"id", "seq", "t", "x", "y"}``
(where the Map Manager says it is) every ``PUBLISH_EVERY_S`` and prints ``sent <seq> <t> <x>
<y>``. Best-effort QoS: a message the radio loses is lost, as the MQTT example's QoS 0 is."""
import json
import os
import signal
import sys
import time
import urllib.request

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # the first process: no default action
me = os.environ["RUNE_SPACE"]
every = float(os.environ.get("PUBLISH_EVERY_S", "0.5"))
qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
rclpy.init()
node = rclpy.create_node(me.replace("-", "_"))


def where() -> dict | None:
    try:
        with urllib.request.urlopen(os.environ["RUNE_POSITION_URL"], timeout=2) as answer:
            return json.load(answer)
    except OSError as exc:  # 503 until the run's first step has placed it
        print(f"position: {exc}", flush=True)
        return None


if sys.argv[1:] == ["base"]:
    def heard(msg: String) -> None:
        state = json.loads(msg.data)
        print(f"robots/{state['id']} {msg.data}", flush=True)

    node.create_subscription(String, "robot_state", heard, qos)
    rclpy.spin(node)
else:
    pub = node.create_publisher(String, "robot_state", qos)
    seq = 0
    while True:
        here = where()
        if here is not None:
            seq += 1
            pub.publish(String(data=json.dumps({"id": me, "seq": seq, "t": here["t"],
                                                "x": here["x"], "y": here["y"]})))
            print(f"sent {seq} {here['t']} {here['x']:.3f} {here['y']:.3f}", flush=True)
        rclpy.spin_once(node, timeout_sec=0)
        time.sleep(every)
