"""Barrier round trip with 111 spaces as real processes: ``make bench-barrier``.

The master side is the project's own: :class:`StepBarrier` behind the space endpoint
(:mod:`rune_master.step.space_endpoint`) on 127.0.0.1. Each space is a separate process
running :class:`runespace.barrier_client.BarrierClient`, arriving at every barrier with no work
in between (as fast as possible mode). One round is the time from the release of barrier k to
the moment every space has arrived at barrier k+1: what the barrier itself costs per step.

Last line: ``barrier: spaces=111 steps=<n> p50_ms=<x> p99_ms=<y>`` (target p99 ≤ 10 ms).

``--floor`` keeps the master and the socket but has the spaces only move bytes; ``--native``
runs the same round in C on both sides (``barrier_floor.c``, built with ``cc``): what the kernel
and the scheduler alone cost for this many processes on this machine; ``--native --python``
keeps the C master and makes each space the least a Python process can be
(``barrier_floor_space.py``). ``--against-floor`` runs the project's barrier and that floor in
turn, twice each, in the same invocation (the same load, the same caches), and ends with
``barrier-vs-floor: p99_ms=<x> floor_p99_ms=<y> ratio=<x/y>`` (the bar: ratio ≤ 1.5) and a
floor space's CPU per round, its start-up left out: the least a Python space's barrier round
(one wake-up, one receive, one send) costs here (``floor_space_cpu_us=<us>``).
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import uvloop
from websockets.frames import Frame as WsFrame
from websockets.frames import Opcode

from rune_master.step.barrier import StepBarrier
from rune_master.step.space_endpoint import SpaceEndpoint
from runespace.barrier_client import BarrierClient, ExperimentStopped, SpaceIdentity
from runespace.protocol import encode_arrive


class _Run:
    """The part of an experiment the space endpoint talks to: a real barrier, no containers."""

    def __init__(self, names: list[str]) -> None:
        self.barrier = StepBarrier(names)
        self.ready = asyncio.Event()
        self.ready.set()
        self.tokens = {n: f"token-{n}" for n in names}

    def space_of_token(self, token: str) -> str | None:
        return next((n for n, t in self.tokens.items() if t == token), None)


def space_process(url: str, name: str, start: mp.Barrier, cpu_us: mp.Value,
                  floor: bool) -> None:
    me = SpaceIdentity(url, name, f"token-{name}")
    with BarrierClient(me) as client:
        start.wait(timeout=300)
        arrive = _floor_arrive(client) if floor else client.arrive
        k = 0
        cpu0 = time.process_time()
        try:
            while True:
                arrive(k)
                k += 1
        except ExperimentStopped:
            pass
        with cpu_us.get_lock():
            cpu_us.value += (time.process_time() - cpu0) / max(1, k) * 1e6


def _floor_arrive(client: BarrierClient):
    """``--floor``: the least a space can do per step on this socket (frame out, bytes in, no
    decoding), to tell the cost of processes and the kernel from the client's own."""
    sock = client._sock

    def arrive(k: int) -> None:
        sock.sendall(WsFrame(Opcode.TEXT, encode_arrive(k)).serialize(mask=True))
        if b'"stop"' in sock.recv(1 << 16):
            raise ExperimentStopped("over")

    return arrive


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


async def bench(spaces: int, steps: int, floor: bool) -> list[float]:
    names = [f"s{i:03d}" for i in range(spaces)]
    run = _Run(names)
    port = free_port()

    def lookup(token: str) -> tuple[_Run, str] | None:
        space = run.space_of_token(token)
        return (run, space) if space else None

    server = await SpaceEndpoint(lookup).serve("127.0.0.1", port)
    # Not fork: a child forked here inherits the server's sockets (so a closed connection never
    # ends) and its event loop. The fork server starts clean and forks the spaces from there.
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["runespace.barrier_client"])
    start = ctx.Barrier(spaces + 1)
    cpu_us = ctx.Value("d", 0.0)
    procs = [ctx.Process(target=space_process,
                         args=(f"http://127.0.0.1:{port}", n, start, cpu_us, floor),
                         daemon=True)
             for n in names]
    for p in procs:
        p.start()
    everyone_connected = asyncio.Event()
    await asyncio.to_thread(start.wait, 300)
    everyone_connected.set()
    cpu0 = time.process_time()
    rounds = await master(run, steps, port, everyone_connected)
    cpu_ms = (time.process_time() - cpu0) / max(1, len(rounds)) * 1e3
    print(f"# the master's CPU per round: {cpu_ms:.2f} ms")

    def join_all() -> None:  # off the loop: the spaces' Stop messages are sent from it
        for p in procs:
            p.join(10)

    await asyncio.to_thread(join_all)
    print(f"# the spaces' CPU per round, all together: {cpu_us.value / 1e3:.2f} ms")
    server.close()
    await server.wait_closed()
    return rounds


def native(spaces: int, steps: int, python_spaces: bool) -> dict[str, float]:
    """Build and run ``barrier_floor.c``; its numbers, also printed in the benchmark's
    last-line format."""
    here = Path(__file__).resolve().parent
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise SystemExit("bench: --native needs a C compiler (cc)")
    binary = here.parents[1] / ".cache" / "bench" / "barrier_floor"
    binary.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run([cc, "-O2", "-Wall", "-o", str(binary), str(here / "barrier_floor.c")],
                   check=True)
    command = [str(binary), str(spaces), str(steps)]
    if python_spaces:
        command.append(f"{sys.executable} {here / 'barrier_floor_space.py'}")
    out = subprocess.run(command, check=True, capture_output=True, text=True).stdout.split()
    got = dict(field.split("=") for field in out)
    print(f"# {os.cpu_count()} cores; CPU per round: the master's {got['master_cpu_ms']} ms, "
          f"the spaces' together {got['spaces_cpu_ms']} ms (with their start-up)")
    name = "barrier-native-python" if python_spaces else "barrier-native"
    print(f"{name}: spaces={spaces} steps={steps} p50_ms={got['p50_ms']} "
          f"p99_ms={got['p99_ms']}")
    return {k: float(v) for k, v in got.items()}


def project_barrier(spaces: int, steps: int, floor: bool = False) -> np.ndarray:
    """The project's barrier: ``steps`` rounds (ms), after the first, and their line printed."""
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:  # as the master runs
        rounds = np.array(runner.run(bench(spaces, steps, floor))) * 1e3
    print(f"# {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; rounds after the first:"
          f" mean {rounds.mean():.2f} ms, max {rounds.max():.2f} ms")
    print(f"barrier{'-floor' if floor else ''}: spaces={spaces} steps={len(rounds)} "
          f"p50_ms={np.percentile(rounds, 50):.2f} p99_ms={np.percentile(rounds, 99):.2f}")
    return rounds


def against_floor(spaces: int, steps: int) -> None:
    """The project's barrier and the Python floor in turn, twice; the worse p99 of each is
    compared (a turn that met a burst of the host's own work counts against both alike). The
    floor's second turn is twice as long: the spaces' CPU per round without their start-up is
    then 2·r(2N) − r(N), where r(N) is the total over N rounds divided by N."""
    ours, floors, per_round = [], [], []
    for n in (steps, 2 * steps):
        ours.append(float(np.percentile(project_barrier(spaces, steps), 99)))
        got = native(spaces, n, python_spaces=True)
        floors.append(got["p99_ms"])
        per_round.append(got["spaces_cpu_ms"])
    p99, floor = max(ours), max(floors)
    space_us = (2 * per_round[1] - per_round[0]) / spaces * 1e3
    print(f"barrier-vs-floor: spaces={spaces} steps={steps} p99_ms={p99:.2f} "
          f"floor_p99_ms={floor:.2f} ratio={p99 / floor:.2f} floor_space_cpu_us={space_us:.0f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spaces", type=int, default=111)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--floor", action="store_true", help=_floor_arrive.__doc__)
    ap.add_argument("--native", action="store_true", help=native.__doc__)
    ap.add_argument("--python", action="store_true",
                    help="with --native: the spaces are minimal Python processes")
    ap.add_argument("--against-floor", action="store_true", help=against_floor.__doc__)
    args = ap.parse_args()
    if args.against_floor:
        against_floor(args.spaces, args.steps)
    elif args.native:
        native(args.spaces, args.steps, args.python)
    else:
        project_barrier(args.spaces, args.steps, args.floor)
    return 0


if __name__ == "__main__":
    sys.exit(main())
