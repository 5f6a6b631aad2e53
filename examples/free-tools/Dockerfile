# Unmodified programs for free-running spaces: Debian's packages (packages.txt, built on the
# host like every image here) and the examples' small shell and Python scripts. No testbed code.
# They run as nobody: a space holds no capability anyway (mosquitto, started as root, would try
# to switch users and fail).
ARG TOOLS_BASE
FROM ${TOOLS_BASE}
COPY *.sh *.py /usr/local/bin/
USER 65534:65534
CMD ["sleep", "infinity"]
