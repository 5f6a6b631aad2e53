# The layer all three images share: the runtime (pinned third-party wheels in /opt/rune) plus the
# project's one wheel. The per-image Dockerfiles only add their entry point on top of it.
ARG RUNTIME_IMAGE
FROM ${RUNTIME_IMAGE}
COPY *.whl /tmp/wheel/
RUN /opt/rune/bin/pip install -q --no-index --no-deps --no-compile /tmp/wheel/*.whl \
 && rm -rf /tmp/wheel
