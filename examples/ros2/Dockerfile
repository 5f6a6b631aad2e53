# A ROS 2 node as an unmodified program of a free-running space: Debian's Python 3.11 and ROS
# 2's wheels from the package index (fetched on the host into wheels/, installed here with no
# network), and the example's node. No testbed code.
ARG TOOLS_BASE
FROM ${TOOLS_BASE}
COPY wheels /tmp/wheels
RUN python3 -m venv /opt/ros && /opt/ros/bin/pip install -q --no-index --no-compile \
        --find-links /tmp/wheels -r /tmp/wheels/requirements.txt && rm -rf /tmp/wheels
COPY ros_state.py /usr/local/bin/
ENV PATH=/opt/ros/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
# Fast DDS over UDP only (its shared-memory transport would look for peers in a /dev/shm that
# each container has its own of); the ROS domain may be set by the scenario's environment
ENV FASTDDS_BUILTIN_TRANSPORTS=UDPv4 RMW_IMPLEMENTATION=rmw_fastrtps_cpp PYTHONUNBUFFERED=1
# nobody has no home: ROS 2 keeps its logs under ROS_HOME
USER 65534:65534
ENV ROS_HOME=/tmp/ros
CMD ["sleep", "infinity"]
