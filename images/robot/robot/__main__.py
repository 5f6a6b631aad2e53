"""Run a robot space: take part in every step until the master stops the experiment."""

from __future__ import annotations

from robot.space import RobotSpace
from runespace.barrier_client import SpaceIdentity
from runespace.startup import exit_now, log_crash, run_steps, start


def main() -> int:
    me = SpaceIdentity.from_env()
    config, log = start(me)
    try:
        try:
            space = RobotSpace(config, log)
        except Exception:
            log_crash(log, "start")
            raise
        log.flush()
        try:
            run_steps(me, log, None, space.step, meanwhile=space.await_frame)
        finally:
            space.close()
    finally:
        log.close()
    return 0


if __name__ == "__main__":
    exit_now(main())  # a crash still goes the usual way: traceback, exit status 1
