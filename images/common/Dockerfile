# The layer all three images share: the runtime (pinned third-party wheels in /opt/rune) plus the
# project's one wheel. The per-image Dockerfiles only add their entry point on top of it.
ARG RUNTIME_IMAGE
FROM ${RUNTIME_IMAGE}
COPY *.whl /tmp/wheel/
# Compiled here: the spaces mount /opt/rune read-only (rune_master.site.containers, the shared
# runtime), so a module compiled at start-up would be compiled again by every space, every run.
RUN /opt/rune/bin/pip install -q --no-index --no-deps /tmp/wheel/*.whl \
 && rm -rf /tmp/wheel
