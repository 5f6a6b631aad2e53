"""Run a robot space: take part in every step until the master stops the experiment."""

from __future__ import annotations

import sys

from runespace.barrier import BarrierClient, ExperimentStopped, SpaceIdentity, fetch_config
from runespace.protocol import RobotReport


def main() -> int:
    me = SpaceIdentity.from_env()
    fetch_config(me, timeout_s=300)
    with BarrierClient(me) as barrier:
        k = 0
        try:
            while True:
                barrier.arrive(k, RobotReport(state="moving"))
                k += 1
        except ExperimentStopped as stop:
            print(f"robot {me.space}: stopped at barrier {k}: {stop}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
