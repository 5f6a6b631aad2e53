#!/usr/bin/env python3
"""A robot publishing its state to the base station over MQTT (paho-mqtt, QoS 0), once a
second: where it is (from the Map Manager's JSON position) and a sequence number, so that the
base's log shows what was delivered. Prints "sent <seq> <t> <x> <y>" for each message it sends
(QoS 0: a message sent while the connection is down is lost, as it would be on a robot)."""
import json
import os
import signal
import sys
import time
import urllib.request

import paho.mqtt.client as mqtt

me = os.environ["RUNE_SPACE"]
broker = os.environ.get("MQTT_BROKER", "base")
every = float(os.environ.get("PUBLISH_EVERY_S", "1"))
keepalive = int(os.environ.get("MQTT_KEEPALIVE_S", "5"))  # a dead link noticed within 1.5x
signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # the first process: no default action
client = mqtt.Client(client_id=me)
while True:
    try:
        client.connect(broker, 1883, keepalive=keepalive)
        break
    except OSError as exc:
        print(f"connect {broker}: {exc}", flush=True)
        time.sleep(1)
client.loop_start()
seq = 0
while True:
    try:
        with urllib.request.urlopen(os.environ["RUNE_POSITION_URL"], timeout=2) as answer:
            here = json.load(answer)
    except OSError as exc:  # 503 until the run's first step has placed it
        print(f"position: {exc}", flush=True)
        time.sleep(every)
        continue
    seq += 1
    sent = client.publish(f"robots/{me}", json.dumps({"seq": seq, "t": here["t"],
                                                      "x": here["x"], "y": here["y"]}), qos=0)
    print(f"sent {seq} {here['t']} {here['x']:.3f} {here['y']:.3f} rc={sent.rc}", flush=True)
    time.sleep(every)
