# The RUNE-like master: REST control API, step barrier, ΔQ push into the robots' namespaces.
# It works from outside the spaces, so unlike them it needs the host's pid and network namespaces,
# the capabilities to enter and shape them, and the engine's socket (README, "The master in its
# image"):
#   docker run --pid host --network host --cap-add NET_ADMIN --cap-add SYS_ADMIN \
#     --cap-add SYS_PTRACE -v /var/run/docker.sock:/var/run/docker.sock rune-master:TAG serve
ARG APP_IMAGE
FROM ${APP_IMAGE}
# The master's own extras (images/build.py IMAGE_EXTRAS: foxglove's mcap and foxglove-sdk), from
# the wheels the host built; the spaces' images do not have them.
COPY wheels /tmp/wheels
RUN /opt/rune/bin/pip install -q --no-index --no-compile --find-links /tmp/wheels \
      -r /tmp/wheels/requirements.txt && rm -rf /tmp/wheels
ENTRYPOINT ["/opt/rune/bin/rune"]
CMD ["serve"]
