#!/bin/sh
# A base station: an MQTT broker on the experiment network, and a subscriber that prints each
# robot's state as it arrives ("<topic> <payload>", one line each).
trap 'kill -TERM "$broker" "$sub" 2>/dev/null; exit 0' TERM INT
printf 'listener 1883 0.0.0.0\nallow_anonymous true\npersistence false\n' > /tmp/mosquitto.conf
mosquitto -c /tmp/mosquitto.conf &
broker=$!
sleep 1
mosquitto_sub -h 127.0.0.1 -v -t 'robots/#' &
sub=$!
wait "$sub"
