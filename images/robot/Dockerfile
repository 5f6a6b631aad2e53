# The robot space: agent loop and planner. Runs unprivileged (no capabilities, no Docker socket);
# its WLAN is shaped from outside, by the master, in this container's network namespace.
ARG APP_IMAGE
FROM ${APP_IMAGE}
ENTRYPOINT ["/opt/rune/bin/python", "-m", "robot"]
