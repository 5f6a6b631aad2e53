"""Run a robot space: take part in every step until the master stops the experiment."""

from __future__ import annotations

import sys

from robot.space import RobotSpace
from runespace.barrier import BarrierClient, ExperimentStopped, SpaceIdentity
from runespace.logs import JsonlLog
from runespace.protocol import RobotReport
from runespace.startup import config_with_retries, log_crash


def main() -> int:
    me = SpaceIdentity.from_env()
    config = config_with_retries(me)
    log = JsonlLog.for_space(me.space)
    k = 0
    try:
        space = RobotSpace(config, log)
        log.flush()
        with BarrierClient(me) as barrier:
            report = RobotReport(state="idle")
            while True:
                release = barrier.arrive(k, report)
                report = space.step(release)
                k += 1
    except ExperimentStopped as stop:
        log.write("stopped", step=k, why=str(stop))
        print(f"robot {me.space}: stopped at barrier {k}: {stop}", file=sys.stderr)
    except Exception:
        log_crash(log, f"step {k}")
        raise
    finally:
        log.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
