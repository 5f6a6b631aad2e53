"""Run the Map Manager space: initialise the robots, then one Map Manager step per barrier.

Initialize (section 5.2): listen on the management network, wait for every robot to connect and
send it its settings (Table 5.4), then arrive at barrier 0 with the robots at their sources.
"""

from __future__ import annotations

from mapmanager.management import ManagementServer
from mapmanager.position import PositionService
from mapmanager.space import MapManagerSpace, robot_settings
from runespace.barrier_client import SpaceIdentity
from runespace.messages import GPSD_PORT, MANAGEMENT_PORT, POSITION_PORT
from runespace.scenario import Scenario
from runespace.startup import exit_now, log_crash, run_steps, start

#: How long the Map Manager waits for every robot's hello: at most this, and at most half of
#: barrier 0's timeout (it must still arrive there itself; a robot that never connects, the
#: master fails at barrier 0 anyway).
CONNECT_TIMEOUT_S = 120.0


def main() -> int:
    me = SpaceIdentity.from_env()
    # where a robot is (docs/spaces.md): open before the configuration comes, which is when
    # every space is up, so that a free-running program that connects at its start finds it
    # (bring-up starts those once these ports answer)
    position = PositionService("0.0.0.0", None, set(), POSITION_PORT, GPSD_PORT)
    try:
        config, log = start(me)
    except BaseException:
        position.close()
        raise
    scenario = Scenario.from_json(config.scenario)  # once: every space reads the same model
    own = next(a for a in config.directory if a.name == config.space)
    position.configure({a.management_ip: a.name for a in config.directory
                        if a.experiment_ip is not None},
                       {r.id for r in scenario.robots if r.free is not None and r.free.steered})
    server = ManagementServer(own.management_ip, MANAGEMENT_PORT, robot_settings(scenario),
                              log.write)
    try:
        try:
            wait = CONNECT_TIMEOUT_S if config.first_barrier_s is None else \
                min(CONNECT_TIMEOUT_S, config.first_barrier_s / 2)
            missing = server.accept_all(wait)
            log.write("initialised", robots=sorted(server.robots), missing=missing,
                      free=list(scenario.free_ids))
            log.flush()
            space = MapManagerSpace(config, scenario, server, log, position=position)
        except Exception:
            log_crash(log, "initialise")
            raise
        run_steps(me, log, space.report(), space.step,
                  last_words=lambda: {"collisions": space.world.collisions})
    finally:
        position.close()
        server.close()
        log.close()
    return 0


if __name__ == "__main__":
    exit_now(main())  # a crash still goes the usual way: traceback, exit status 1
