# A robot module image made from the SDK alone: the pinned third-party runtime (/opt/rune) and
# the SDK's wheel (runespace, no master code), plus one file. images/build.py builds it as
# straight-robot:<version>; a RUNE file registers it with
#   MODULE(straight_robot.so.*, robot, straight-robot)
ARG RUNTIME_IMAGE
FROM ${RUNTIME_IMAGE}
COPY *.whl /tmp/wheel/
RUN /opt/rune/bin/pip install -q --no-index --no-deps /tmp/wheel/*.whl && rm -rf /tmp/wheel
COPY robot.py /opt/straight-robot/robot.py
ENTRYPOINT ["/opt/rune/bin/python", "/opt/straight-robot/robot.py"]
