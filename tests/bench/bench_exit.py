"""What one container's exit costs the engine, by the networks it is on: ``make bench-exit``.

The end of a run is bounded by it: the spaces stop one at a time (Docker 20.10 miscounts a
network's endpoints when many of its containers exit at once, moby/moby#42119), and every
space is on two networks (management, experiment). Here ``--containers`` containers of the
robot image, each asleep, are on no network, on one, then on two internal bridges like an
experiment's; each is killed and waited for in turn (kill → ``wait`` returning, the same call
the master waits with), then removed. Everything made carries the experiment labels of a
throw-away experiment id, so ``make down`` removes what a crash here leaves.

One line per count: ``exit: networks=<k> median_ms=<x> max_ms=<y> remove_median_ms=<z>``;
then the way round the engine's serial exits that does not work: every container taken off its
two networks one at a time while it runs (the endpoints go one at a time, as the miscount needs),
then all of them killed ``TEARDOWN_CONCURRENCY`` at a time:
``exit: networks=2 detached_first per_container_ms=<x> detach_median_ms=<y> kills_s=<z>``;
then the way the master stops its spaces (``site.node.stop_one_at_a_time``): one at a time, the
next one taken off the second network while this one exits, so that each network has one
endpoint going at a time: ``exit: networks=2 pipelined per_container_ms=<x>``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import uuid
from concurrent.futures import ThreadPoolExecutor

import docker

from rune_master.site.containers import TEARDOWN_CONCURRENCY, DockerRuntime
from rune_master.site.labels import experiment_labels
from rune_master.site.resources import container_name


def asleep(client: docker.DockerClient, image: str, experiment: str, networks: list[str],
           count: int, prefix: str) -> list[str]:
    """``count`` running containers of ``image``, each asleep, on ``networks`` (ids)."""
    made = []
    for i in range(count):
        c = client.containers.create(
            image, None, entrypoint=["sleep", "1000"], labels=experiment_labels(experiment),
            name=container_name(experiment, f"{prefix}-{i:03d}"),
            network=networks[0] if networks else "none")
        for net in networks[1:]:
            client.networks.get(net).connect(c)
        c.start()
        made.append(c.id)
    time.sleep(1.0)  # let the engine settle after the starts
    return made


def exits(client: docker.DockerClient, image: str, experiment: str, networks: list[str],
          count: int) -> tuple[list[float], list[float]]:
    """Kill→wait and remove times (s) of ``count`` containers on ``networks``."""
    made = asleep(client, image, experiment, networks, count, f"x{len(networks)}")
    api, stop_s, remove_s = client.api, [], []
    for cid in made:
        t0 = time.monotonic()
        api.kill(cid)
        api.wait(cid)
        stop_s.append(time.monotonic() - t0)
    for cid in made:
        t0 = time.monotonic()
        api.remove_container(cid)
        remove_s.append(time.monotonic() - t0)
    return stop_s, remove_s


def detached_first(client: docker.DockerClient, image: str, experiment: str,
                   networks: list[str], count: int) -> tuple[float, list[float], float]:
    """Total time (s), each container's detach (s), and the parallel kills' time (s)."""
    made = asleep(client, image, experiment, networks, count, "d")
    api, detach_s = client.api, []
    t0 = time.monotonic()
    for cid in made:
        t = time.monotonic()
        for net in networks:
            api.disconnect_container_from_network(cid, net)
        detach_s.append(time.monotonic() - t)
    t1 = time.monotonic()

    def kill(cid: str) -> None:
        api.kill(cid)
        api.wait(cid)

    with ThreadPoolExecutor(TEARDOWN_CONCURRENCY) as pool:
        list(pool.map(kill, made))
    t2 = time.monotonic()
    for cid in made:
        api.remove_container(cid)
    return t2 - t0, detach_s, t2 - t1


def pipelined(client: docker.DockerClient, image: str, experiment: str,
              networks: list[str], count: int) -> float:
    """Time (s) to stop ``count`` containers on two networks one at a time, each next one
    taken off the second network while the one before it exits."""
    made = asleep(client, image, experiment, networks, count, "p")
    api = client.api
    t0 = time.monotonic()
    with ThreadPoolExecutor(1) as pool:
        detaching = pool.submit(api.disconnect_container_from_network, made[0], networks[1])
        for i, cid in enumerate(made):
            detaching.result()
            if i + 1 < len(made):
                detaching = pool.submit(api.disconnect_container_from_network, made[i + 1],
                                        networks[1])
            api.kill(cid)
            api.wait(cid)
    total_s = time.monotonic() - t0
    for cid in made:
        api.remove_container(cid)
    return total_s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--containers", type=int, default=20)
    ap.add_argument("--image", default="robot:latest")
    args = ap.parse_args()
    client = docker.from_env()
    experiment = f"exit{uuid.uuid4().hex[:6]}"
    labels = experiment_labels(experiment)
    try:
        nets = [client.networks.create(container_name(experiment, role), driver="bridge",
                                       internal=True, labels=labels).name
                for role in ("management", "experiment")]
        for k in (0, 1, 2):
            stop_s, remove_s = exits(client, args.image, experiment, nets[:k], args.containers)
            print(f"exit: networks={k} median_ms={statistics.median(stop_s) * 1e3:.0f} "
                  f"max_ms={max(stop_s) * 1e3:.0f} "
                  f"remove_median_ms={statistics.median(remove_s) * 1e3:.0f}", flush=True)
        total_s, detach_s, kills_s = detached_first(client, args.image, experiment, nets,
                                                    args.containers)
        print(f"exit: networks=2 detached_first "
              f"per_container_ms={total_s / args.containers * 1e3:.0f} "
              f"detach_median_ms={statistics.median(detach_s) * 1e3:.0f} "
              f"kills_s={kills_s:.2f}", flush=True)
        total_s = pipelined(client, args.image, experiment, nets, args.containers)
        print(f"exit: networks=2 pipelined per_container_ms={total_s / args.containers * 1e3:.0f}",
              flush=True)
    finally:
        DockerRuntime(client).remove(experiment)
    return 0


if __name__ == "__main__":
    sys.exit(main())
