#!/usr/bin/env python3
"""Where am I? Read as existing programs do, from the Map Manager: gpsd's own client library
(python3-gps, as a program that reads a GPS receiver through gpsd would) asking for NMEA
sentences and TPV reports ($RUNE_GPSD), and the JSON position over HTTP ($RUNE_POSITION_URL).
Prints "nmea <sentence>", "tpv <lat> <lon>" and "http <json>" lines."""
import os
import signal
import sys
import threading
import time
import urllib.request

import gps

signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # the first process: no default action
every = float(os.environ.get("WHERE_EVERY_S", "0.5"))


def over_http() -> None:
    while True:
        try:
            with urllib.request.urlopen(os.environ["RUNE_POSITION_URL"], timeout=2) as answer:
                print("http", answer.read().decode().strip(), flush=True)
        except OSError as exc:  # 503 until the run's first step has placed it
            print("http-error", exc, flush=True)
        time.sleep(every)


threading.Thread(target=over_http, daemon=True).start()
host, port = os.environ["RUNE_GPSD"].rsplit(":", 1)
session = gps.gps(host=host, port=int(port),
                  mode=gps.WATCH_ENABLE | gps.WATCH_JSON | gps.WATCH_NMEA)
while session.read() == 0:
    line = session.response.strip()
    if line.startswith("$"):
        print("nmea", line, flush=True)
    elif session.data.get("class") == "TPV":
        print("tpv", session.data.get("lat"), session.data.get("lon"), flush=True)
print("gpsd closed the connection", flush=True)
