"""Run a robot space: take part in every step until the master stops the experiment."""

from __future__ import annotations

import sys

from robot.space import RobotSpace
from runespace.barrier import BarrierClient, ExperimentStopped, SpaceIdentity, fetch_config
from runespace.logs import JsonlLog
from runespace.protocol import RobotReport


def main() -> int:
    me = SpaceIdentity.from_env()
    config = fetch_config(me, timeout_s=300)
    log = JsonlLog.for_space(me.space)
    space = RobotSpace(config, log)
    with BarrierClient(me) as barrier:
        k, report = 0, RobotReport(state="idle")
        try:
            while True:
                release = barrier.arrive(k, report)
                report = space.step(release)
                k += 1
        except ExperimentStopped as stop:
            log.write("stopped", step=k, why=str(stop))
            print(f"robot {me.space}: stopped at barrier {k}: {stop}", file=sys.stderr)
        finally:
            log.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
