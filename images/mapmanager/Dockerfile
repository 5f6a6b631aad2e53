# The Map Manager space: ground truth, emulated hardware, collision detection.
ARG APP_IMAGE
FROM ${APP_IMAGE}
ENTRYPOINT ["/opt/rune/bin/python", "-m", "mapmanager"]
