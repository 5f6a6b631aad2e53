"""Run the Map Manager space: report ground truth at every barrier."""

from __future__ import annotations

import sys

from mapmanager.world import World
from runespace.barrier import BarrierClient, ExperimentStopped, SpaceIdentity, fetch_config
from runespace.protocol import WorldReport


def main() -> int:
    me = SpaceIdentity.from_env()
    config = fetch_config(me, timeout_s=300)
    world = World.from_scenario(config.scenario)
    with BarrierClient(me) as barrier:
        k = 0
        try:
            while True:
                velocities = {i: (float(v[0]), float(v[1]))
                              for i, v in zip(world.ids, world.velocity, strict=True)}
                report = WorldReport(positions=world.present(), velocities=velocities,
                                     arrived=[i for i, a in zip(world.ids, world.arrived,
                                                                strict=True) if a])
                release = barrier.arrive(k, report)
                world.advance(release.step_s)
                k += 1
        except ExperimentStopped as stop:
            print(f"map manager: stopped at barrier {k}: {stop}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
