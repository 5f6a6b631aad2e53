"""The step engine with its real barrier, clock and link table, and spaces as coroutines.

Spaces here are asyncio tasks speaking the barrier's own API (what the WebSocket endpoint
forwards); the QOMET model is the real one. Only the shaper is a recorder: what it would do to
the kernel is tested in the shaper's own tiers.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from polling import eventually, within

from channel import PRESETS, WlanModel
from channel.deltaq import DeltaQMatrix
from rune_master.step.barrier import StepBarrier
from rune_master.step.clock import FAST, REALTIME, StepClock
from rune_master.step.deltaq import DeltaQTable
from rune_master.step.engine import StepEngine
from runespace.protocol import Release, Stop, WorldReport

ROBOTS = ("rb01", "rb02")


def make_engine(mode: str = FAST, time_limit_s: float = 5.0, timeout_s: float = 0.5,
                clock: StepClock | None = None, on_event=lambda event: None):
    indoor = PRESETS["indoor"]
    model = WlanModel([indoor.radio] * 2, indoor.environment.__class__(alpha=5.6, sigma_db=0.0),
                      interference=False)
    links = DeltaQTable(model, ROBOTS, {"rb01": ["rb02"], "rb02": ["rb01"]},
                      np.random.default_rng(1))
    applied: list[tuple[str, dict]] = []

    async def shape(step: DeltaQMatrix) -> int:  # what the shaper would be handed, per robot
        rows = {r: {d: step.delta_q(r, d) for d in links.peers[r]} for r in step.nodes}
        applied.extend(rows.items())
        return sum(len(row) for row in rows.values())

    events: list[dict] = []

    def publish(event: dict) -> None:
        events.append(event)
        on_event(event)

    barrier = StepBarrier(["mm", *ROBOTS])
    engine = StepEngine(barrier=barrier, clock=clock or StepClock(0.25, mode), deltaq=links,
                        shape=shape,
                        map_manager="mm", robots=ROBOTS, barrier_timeout_s=timeout_s,
                        first_barrier_timeout_s=timeout_s,
                        time_limit_s=time_limit_s, publish=publish)
    return engine, barrier, applied, events


async def map_manager(barrier: StepBarrier, seen: list):
    """Robots start 5 m apart and part at 2 m per step: connected, then out of range."""
    k = 0
    while True:
        x = 5.0 + 2.0 * k
        world = WorldReport(positions={"rb01": (0.0, 0.0), "rb02": (x, 0.0)})
        reply = await barrier.arrive("mm", k, world)
        if isinstance(reply, Stop):
            return
        seen.append((k, x, reply))
        k += 1


async def robot(barrier: StepBarrier, name: str, quit_after: int | None = None) -> list:
    releases = []
    k = 0
    while quit_after is None or k < quit_after:
        reply = await barrier.arrive(name, k, None)
        if isinstance(reply, Stop):
            return releases
        releases.append(reply)
        k += 1
    return releases


async def run_all(engine, barrier, quit_after=None):
    seen: list = []
    tasks = [map_manager(barrier, seen), robot(barrier, "rb01"),
             robot(barrier, "rb02", quit_after)]
    why, *results = await asyncio.gather(engine.run(), *tasks)
    return why, seen, results


def test_steps_release_in_order_with_emulated_time():
    engine, barrier, _applied, events = make_engine(time_limit_s=2.0)
    why, _seen, (_, rb01, rb02) = asyncio.run(run_all(engine, barrier))
    assert "time limit" in why
    assert [r.step for r in rb01] == list(range(9))  # t_0 … t_8 = 2.0 s
    assert [r.t for r in rb01] == pytest.approx([0.25 * k for k in range(9)])
    assert all(isinstance(r, Release) and r.connected is None for r in rb01 + rb02)
    assert [e["step"] for e in events if e["event"] == "step"] == list(range(9))


def test_map_manager_learns_connected_pairs_as_robots_part():
    engine, barrier, _, _ = make_engine(time_limit_s=3.0)
    _, seen, _ = asyncio.run(run_all(engine, barrier))
    range_m = 18.26  # indoor preset, σ = 0 (channel.connection_range)
    for _, x, release in seen:
        expect = [("rb01", "rb02"), ("rb02", "rb01")] if x < range_m - 0.5 else []
        if abs(x - range_m) > 0.5:
            assert sorted(release.connected) == expect, x


def test_shaper_gets_each_robots_row_every_step():
    engine, barrier, applied, _ = make_engine(time_limit_s=1.0)
    asyncio.run(run_all(engine, barrier))
    senders = [r for r, _ in applied]
    assert senders.count("rb01") == senders.count("rb02") == 5
    first = dict(applied)["rb01"]
    assert set(first) == {"rb02"} and first["rb02"].loss < 0.01


def test_space_that_stops_arriving_is_failed_and_the_run_goes_on():
    engine, barrier, _, events = make_engine(time_limit_s=2.0, timeout_s=0.2)
    why, _, (_, rb01, rb02) = asyncio.run(run_all(engine, barrier, quit_after=3))
    assert len(rb02) == 3 and len(rb01) == 9
    failed = [e for e in events if e["event"] == "space_failed"]
    assert [(e["space"], e["step"]) for e in failed] == [("rb02", 3)]
    assert "rb02" in barrier.failed and "time limit" in why


def test_pause_holds_the_release_and_resume_continues():
    paused_at: list[int] = []

    def pause_at_step_3(event: dict) -> None:
        # mid-run, from inside the engine's own step: a fast run goes through its 21 steps
        # while a poller sleeps, however short its sleep, on a loaded machine
        if event["event"] == "step" and event["step"] == 3 and not paused_at:
            engine.pause()
            paused_at.append(engine.status.step)

    engine, barrier, _, _events = make_engine(time_limit_s=5.0, on_event=pause_at_step_3)

    async def scenario():
        run = asyncio.gather(run_all(engine, barrier))
        await eventually(lambda: paused_at, 5, "step 3")
        at_pause = paused_at[0]
        await eventually(lambda: engine.status.held is not None, 5,
                         lambda: f"the pause to hold a step ({engine.status})")
        held = engine.status.held
        released = engine.status.step
        # held at the gate: every space waits at the held barrier, and nothing moves however
        # long the loop turns (a fast run would go through its 21 steps in a few dozen)
        for _ in range(200):
            await asyncio.sleep(0)
        assert (engine.status.step, engine.status.held) == (released, held), engine.status
        assert all(barrier.waiting(s) for s in ("mm", *ROBOTS)) and not run.done()
        assert engine.paused
        engine.resume()
        await run
        return at_pause, released, held

    at_pause, released, held = asyncio.run(scenario())
    assert 3 <= at_pause < 20
    # at most the step already past the gate is released; the next one is held
    assert released in (at_pause, at_pause + 1) and held == released + 1
    assert engine.status.held is None
    assert engine.status.step == 20 and "time limit" in engine.status.finished


def test_realtime_mode_paces_steps_at_the_step_length():
    # the clock's time moves only while the engine waits on it, so the spaces' and the
    # engine's own work take no time: each barrier must go at its instant t0 + k·Δ exactly
    # (a real clock on a loaded machine releases late by however long the machine took)
    now = [0.0]

    async def sleep(s: float) -> None:  # the fake clock's: time passes, nothing is waited for
        now[0] += s

    clock = StepClock(0.25, REALTIME, now=lambda: now[0], sleep=sleep)
    engine, barrier, _, events = make_engine(mode=REALTIME, time_limit_s=1.0, clock=clock)
    released: list[float] = []

    def publish(event: dict) -> None:  # a step's event comes right after its release
        if event["event"] == "step":
            released.append(now[0])
        events.append(event)

    engine.publish = publish
    asyncio.run(run_all(engine, barrier))
    assert released == [0.0, 0.25, 0.5, 0.75, 1.0], released
    assert clock.late == 0 and [e["late"] for e in events if e["event"] == "step"] == [0] * 5


def test_link_table_applies_conduits_and_overrides_to_the_shaper_matrices():
    indoor = PRESETS["indoor"]
    model = WlanModel([indoor.radio] * 3, indoor.environment.__class__(alpha=5.6, sigma_db=0.0),
                      interference=False)
    nodes = ("a", "b", "c")
    links = DeltaQTable(model, nodes, {"a": ["b", "c"], "b": ["a"], "c": ["a"]},
                      np.random.default_rng(0))
    links.update({"a": (0, 0), "b": (3, 0), "c": (0, 4)}, {})
    step = links.snapshot()
    linked = step.linked
    assert linked[0, 1] and linked[0, 2] and linked[1, 0]
    assert not linked[1, 2] and not linked[2, 1]  # no conduit between b and c
    assert links.delta_q("b", "c").cut
    from channel.deltaq import DeltaQ

    links.set_override("a", "b", DeltaQ(loss=0.3, delay_ms=20.0, jitter_ms=0.0,
                                        bandwidth_bps=2e6))
    assert not step.linked[0, 1] or step.loss[0, 1] != 0.3  # taken before: unchanged
    step = links.snapshot()
    assert (step.loss[0, 1], step.delay_ms[0, 1], step.bandwidth_bps[0, 1]) == (0.3, 20.0, 2e6)
    assert step.linked[0, 1] and step.delta_q("a", "b").loss == 0.3
    links.set_override("a", "c", DeltaQ(1.0, 0.0, 0.0, 0.0))
    assert not links.linked()[0, 2] and ("a", "c") not in links.connected_pairs()
    assert links.clear_override("a", "c") and links.linked()[0, 2]


def test_one_long_step_is_one_overrun_and_the_catch_up_is_late_not_overrun():
    now = [0.0]

    async def sleep(s: float) -> None:  # the fake clock's: time passes, nothing is waited for
        now[0] += s

    clock = StepClock(0.25, REALTIME, now=lambda: now[0], sleep=sleep)
    clock.start()
    busy = [0.1, 0.1, 0.9, 0.1, 0.1, 0.1, 0.1, 0.1]  # step 2 takes 0.9 s; Δ = 0.25 s
    overran = []
    for k, b in enumerate(busy, start=1):
        now[0] += b
        overran.append(asyncio.run(clock.wait_release(k, b)))
    assert overran == [False, False, True, False, False, False, False, False]
    assert clock.overruns == 1
    # released at 0.25, 0.5, then 1.4 (due 0.75), 1.5 (1.0), 1.6 (1.25), 1.7 (1.5), 1.8 ≥ due 1.75
    assert clock.late == 5 and abs(clock.max_lag_s - 0.65) < 1e-9


def test_an_owner_that_stops_the_spaces_itself_finds_them_waiting_and_stops_one_at_a_time():
    async def scenario():
        engine, barrier, _, events = make_engine(time_limit_s=1.0)
        engine.stop_spaces_at_end = False
        tasks = [asyncio.ensure_future(t) for t in
                 (map_manager(barrier, []), robot(barrier, "rb01"), robot(barrier, "rb02"))]
        why = await engine.run()
        # all at the last barrier, none told to stop (a Stop takes a space off the waiting)
        assert "time limit" in why
        assert [barrier.waiting(s) for s in ("mm", *ROBOTS)] == [True] * 3
        assert not any(t.done() for t in tasks)
        finished = next(e for e in events if e["event"] == "finished")
        assert finished["master_cpu_s"] >= 0
        assert barrier.stop_space("rb01", why)  # waiting: its Stop now, alone
        await within(tasks[1], 5, "rb01 to take its Stop")
        assert [barrier.waiting(s) for s in ("mm", *ROBOTS)] == [True, False, True]
        assert [t.done() for t in tasks] == [False, True, False]
        assert not barrier.stop_space("rb01", why)  # gone: nothing waits
        barrier.stop(why)
        await asyncio.gather(*tasks)

    asyncio.run(scenario())


def test_a_failed_robot_is_silenced_and_named_to_the_map_manager():
    """After rb02 misses a barrier, its pairs are cut and every release to the Map Manager
    names it out of the run (so it stops waiting for it and keeps it as an obstacle)."""
    engine, barrier, applied, _ = make_engine(time_limit_s=2.0, timeout_s=0.2)
    _, seen, _ = asyncio.run(run_all(engine, barrier, quit_after=3))
    outs = {k: release.out for k, _, release in seen}
    assert all(outs[k] == [] for k in range(3)) and all(outs[k] == ["rb02"] for k in outs
                                                         if k > 3), outs
    last = dict(applied)["rb01"]["rb02"]
    assert last.cut and engine.deltaq.silenced == {"rb02"}


class Hook:
    def __init__(self, barrier: StepBarrier, fail_at: int, space: str) -> None:
        self.barrier, self.fail_at, self.space, self.steps = barrier, fail_at, space, []

    async def at_step(self, step: int) -> None:
        self.steps.append(step)
        if step == self.fail_at:
            self.barrier.fail(self.space, "killed by fault 1")


def test_the_hook_runs_every_step_and_a_lost_map_manager_fails_the_run():
    engine, barrier, _, _ = make_engine(time_limit_s=5.0)
    engine.hook = hook = Hook(barrier, 3, "mm")
    why, seen, _ = asyncio.run(run_all(engine, barrier))
    assert hook.steps == [0, 1, 2, 3]
    assert why == "the Map Manager failed: killed by fault 1" and engine.status.failed
    assert [k for k, _, _ in seen] == [0, 1, 2]  # step 3 is never released


def test_every_live_robot_arrived_ends_the_run_without_the_dead_one():
    engine, barrier, _, _ = make_engine(time_limit_s=60.0)
    engine.hook = Hook(barrier, 2, "rb02")

    async def map_manager_where_rb01_arrives(seen: list) -> None:
        k = 0
        while True:
            world = WorldReport(positions={"rb01": (0.0, 0.0), "rb02": (5.0, 0.0)},
                                arrived=["rb01"] if k >= 4 else [])
            reply = await barrier.arrive("mm", k, world)
            if isinstance(reply, Stop):
                return
            seen.append(k)
            k += 1

    async def go():
        seen: list = []
        why, *_ = await asyncio.gather(engine.run(), map_manager_where_rb01_arrives(seen),
                                       robot(barrier, "rb01"), robot(barrier, "rb02"))
        return why, seen

    why, seen = asyncio.run(go())
    assert why == "every live robot arrived (1 out of the run)" and not engine.status.failed
    assert seen == [0, 1, 2, 3]


def test_a_robot_the_map_manager_names_faulty_is_out_of_the_run_at_that_step():
    """WorldReport.faulty (a robot breaking the protocol with the Map Manager): failed at the
    step it is reported, announced once with the Map Manager's reason, named to the Map Manager
    as out in that step's release; the run goes on."""
    engine, barrier, _, events = make_engine(time_limit_s=1.0)
    why_faulty = "step 2: sent '{\"kind\":\"report\"}': id: Field required; expected a report"
    releases: list = []

    async def map_manager_finding_rb02_faulty():
        k = 0
        while True:
            faulty = {"rb02": why_faulty} if k == 3 else {}
            world = WorldReport(positions={"rb01": (0.0, 0.0), "rb02": (5.0, 0.0)},
                                faulty=faulty)
            reply = await barrier.arrive("mm", k, world)
            if isinstance(reply, Stop):
                return
            releases.append(reply)
            k += 1

    async def scenario():
        return await asyncio.gather(engine.run(), map_manager_finding_rb02_faulty(),
                                    robot(barrier, "rb01"), robot(barrier, "rb02"))

    why, _, _, rb02 = asyncio.run(scenario())
    assert "time limit" in why
    failed = [(e["space"], e["step"], e["why"]) for e in events if e["event"] == "space_failed"]
    assert failed == [("rb02", 3, why_faulty)]
    assert barrier.failed == {"rb02": why_faulty}
    assert [r.out for r in releases[2:5]] == [[], ["rb02"], ["rb02"]]
    assert len(rb02) == 3  # released 0-2, then told to stop at barrier 3
