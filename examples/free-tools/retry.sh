#!/bin/sh
# Run a command until it succeeds once (a client whose server may not listen yet), and pass a
# stop on to it: a shell that is a container's first process would otherwise ignore SIGTERM,
# and the run's end would wait for the engine's kill.
trap 'kill -TERM "$child" 2>/dev/null; exit 143' TERM INT
while :; do
    "$@" &
    child=$!
    wait "$child" && exit 0
    sleep 1
done
