"""Barrier round trip with 111 spaces as real processes: ``make bench-barrier``.

The master side is the project's own: :class:`StepBarrier` behind the space endpoint's WebSocket
route (``rune_master.api.space_app``), served by uvicorn on 127.0.0.1. Each space is a separate
process running :class:`runespace.barrier.BarrierClient`, arriving at every barrier with no work
in between (as fast as possible mode). One round is the time from the release of barrier k to
the moment every space has arrived at barrier k+1: what the barrier itself costs per step.

Last line: ``barrier: spaces=111 steps=<n> p50_ms=<x> p99_ms=<y>`` (target p99 ≤ 10 ms).
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import socket
import sys
import time

import numpy as np
import uvicorn

from rune_master.api import space_app
from rune_master.barrier import StepBarrier
from runespace.barrier import BarrierClient, ExperimentStopped, SpaceIdentity


class _Run:
    """The part of an experiment the space endpoint talks to: a real barrier, no containers."""

    def __init__(self, names: list[str]) -> None:
        self.barrier = StepBarrier(names)
        self.ready = asyncio.Event()
        self.ready.set()
        self.tokens = {n: f"token-{n}" for n in names}

    def space_of_token(self, token: str) -> str | None:
        return next((n for n, t in self.tokens.items() if t == token), None)


class _Testbed:
    def __init__(self, run: _Run) -> None:
        self.run = run

    def space_of_token(self, token: str):
        space = self.run.space_of_token(token)
        return (self.run, space) if space else None


def space_process(url: str, name: str, start: mp.Barrier) -> None:
    me = SpaceIdentity(url, name, f"token-{name}")
    with BarrierClient(me) as client:
        start.wait(timeout=300)
        k = 0
        try:
            while True:
                client.arrive(k)
                k += 1
        except ExperimentStopped:
            pass


async def master(run: _Run, steps: int, port: int, ready: asyncio.Event) -> list[float]:
    await ready.wait()
    rounds = []
    released_at = None
    for k in range(steps + 1):
        gathered = await run.barrier.gather(k, 30.0)
        if gathered.failed_now:
            raise SystemExit(f"bench: spaces failed: {gathered.failed_now}")
        if released_at is not None:
            rounds.append(time.perf_counter() - released_at)
        released_at = time.perf_counter()
        run.barrier.release(k, k * 0.25, 0.25)
    run.barrier.stop("benchmark over")
    return rounds


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def bench(spaces: int, steps: int) -> list[float]:
    names = [f"s{i:03d}" for i in range(spaces)]
    run = _Run(names)
    port = free_port()
    config = uvicorn.Config(space_app(_Testbed(run)), host="127.0.0.1", port=port,
                            log_level="warning", lifespan="off", ws_ping_interval=None)
    server = uvicorn.Server(config)
    serving = asyncio.create_task(server.serve())
    while not server.started:
        await asyncio.sleep(0.01)
    ctx = mp.get_context("fork")  # the children share the parent's imports: quick to start
    start = ctx.Barrier(spaces + 1)
    procs = [ctx.Process(target=space_process, args=(f"http://127.0.0.1:{port}", n, start),
                         daemon=True) for n in names]
    for p in procs:
        p.start()
    everyone_connected = asyncio.Event()
    await asyncio.to_thread(start.wait, 300)
    everyone_connected.set()
    rounds = await master(run, steps, port, everyone_connected)
    for p in procs:
        p.join(10)
    server.should_exit = True
    await serving
    return rounds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spaces", type=int, default=111)
    ap.add_argument("--steps", type=int, default=400)
    args = ap.parse_args()
    rounds = np.array(asyncio.run(bench(args.spaces, args.steps))) * 1e3
    print(f"# {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; rounds after the first:"
          f" mean {rounds.mean():.2f} ms, max {rounds.max():.2f} ms")
    print(f"barrier: spaces={args.spaces} steps={len(rounds)} "
          f"p50_ms={np.percentile(rounds, 50):.2f} p99_ms={np.percentile(rounds, 99):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
