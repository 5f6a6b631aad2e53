# A robot module image in C (robot.c): compiled static in a stage of its own, on the Debian image
# of images/cbuild (gcc and libc6-dev, bootstrapped on the host like the base: no network in the
# build), and the image holds the binary alone, no Python, no shell. images/build.py builds it
# as c-robot:<version>; a RUNE file registers it with
#   MODULE(c_robot.so.*, robot, c-robot)
ARG BUILD_IMAGE
FROM ${BUILD_IMAGE} AS build
COPY robot.c /src/robot.c
RUN gcc -O2 -Wall -Wextra -Werror -static -o /robot /src/robot.c -lm

FROM scratch
COPY --from=build /robot /robot
ENTRYPOINT ["/robot"]
