"""The fault injector with its real barrier and ΔQ table; the containers are a recorder.

The step engine calls :meth:`FaultInjector.at_step` between gathering barrier k and its ΔQ; here
the tests call it themselves, step by step. The barrier and the ΔQ table (the real QOMET model,
four robots 2 m apart, every pair linked) are the product's; only the container engine, an edge
this code does not own, is a fake that records what it was asked (``control(op, space)``).
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from polling import eventually, within

from channel import PRESETS, WlanModel
from channel.deltaq import DeltaQ
from rune_master.defaults import FAULTS_FILE as JOURNAL
from rune_master.definitions.errors import Position, Problem
from rune_master.definitions.faults import Fault, FaultModel, resolve_faults
from rune_master.step.barrier import StepBarrier
from rune_master.step.deltaq import DeltaQTable
from rune_master.step.faults import FaultInjector, FaultRejected

ROBOTS = ("rb01", "rb02", "rb03", "rb04")
MM = "map_manager"
SPACES = (MM, *ROBOTS)
STEP_S = 0.25
EVERY_PAIR = ~np.eye(len(ROBOTS), dtype=bool)


def table() -> DeltaQTable:
    indoor = PRESETS["indoor"]
    model = WlanModel([indoor.radio] * len(ROBOTS),
                      indoor.environment.__class__(alpha=5.6, sigma_db=0.0), interference=False)
    links = DeltaQTable(model, ROBOTS, {r: [p for p in ROBOTS if p != r] for r in ROBOTS},
                        np.random.default_rng(1))
    links.update({r: (2.0 * i, 0.0) for i, r in enumerate(ROBOTS)}, {})
    assert (links.snapshot().linked == EVERY_PAIR).all()  # all in range (18 m indoors)
    return links


def plan(*items: dict) -> list[Fault]:
    """Items as a scenario's ``faults:`` would give them, resolved as the loader does."""
    models = [FaultModel.model_validate(item) for item in items]

    def locate(i: int):
        return lambda loc, message: Problem(Position("t.yaml", 1, 1), f"{i} {loc}: {message}")

    faults, problems = resolve_faults(models, spaces=SPACES, robots=ROBOTS, map_manager=MM,
                                      step_s=STEP_S, locate=locate)
    assert not problems, problems
    return faults


class Containers:
    """The container engine, recorded; ``fail`` makes one operation raise. With a ``gate``, an
    unpause is under way (``unpausing`` set) until the test opens the gate; ``done`` lists the
    operations that returned."""

    def __init__(self, fail: str | None = None, gate: asyncio.Event | None = None) -> None:
        self.calls: list[tuple[str, str]] = []
        self.done: list[tuple[str, str]] = []
        self.fail = fail
        self.gate = gate
        self.unpausing = asyncio.Event()

    async def __call__(self, op: str, space: str) -> None:
        self.calls.append((op, space))
        if op == "unpause":
            self.unpausing.set()
            if self.gate is not None:
                await self.gate.wait()  # the engine's answer, when the test says
        if op == self.fail:
            raise RuntimeError(f"docker {op} {space}: no such container")
        self.done.append((op, space))


def injector(tmp_path: Path, faults: Sequence[Fault] = (), control: Containers | None = None,
             ) -> tuple[FaultInjector, StepBarrier, DeltaQTable, Containers]:
    barrier, links, control = StepBarrier(SPACES), table(), control or Containers()
    inj = FaultInjector(faults, barrier, links, control, STEP_S, spaces=SPACES, robots=ROBOTS,
                        map_manager=MM, journal=tmp_path / JOURNAL)
    return inj, barrier, links, control


def journal(tmp_path: Path) -> list[dict]:
    path = tmp_path / JOURNAL
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]


def transitions(tmp_path: Path) -> list[tuple[str, str, int]]:
    return [(line["fault"], line["outcome"], line["step"]) for line in journal(tmp_path)]


def ix(name: str) -> int:
    return ROBOTS.index(name)


# -- kill -------------------------------------------------------------------------------------

def test_a_kill_fails_the_space_at_its_step_and_kills_its_container(tmp_path: Path) -> None:
    faults = plan({"at_s": 1, "kill": "rb02"})  # step 4

    async def run() -> None:
        inj, barrier, _, control = injector(tmp_path, faults)
        for k in range(4):
            await inj.at_step(k)
        assert control.calls == [] and "rb02" in barrier.live and journal(tmp_path) == []
        await inj.at_step(4)
        assert barrier.failed == {"rb02": "killed by fault 1"}
        assert "rb02" not in barrier.live
        assert control.calls == [("kill", "rb02")]
        assert inj.records["1"].outcome == "applied" and inj.records["1"].applied_step == 4
        await inj.at_step(5)
        assert control.calls == [("kill", "rb02")]  # once

    asyncio.run(run())
    [line] = journal(tmp_path)
    assert (line["fault"], line["outcome"], line["step"], line["kind"]) == \
        ("1", "applied", 4, "kill")
    assert line["targets"] == ["rb02"] and line["t"] == pytest.approx(1.0)


def test_a_fault_aimed_at_a_killed_robot_is_skipped_naming_it(tmp_path: Path) -> None:
    faults = plan({"at_s": 1, "kill": "rb02"},
                  {"at_s": 2, "for_s": 1, "pause": "rb02"},
                  {"at_s": 2, "for_s": 1, "link": {"src": "rb01", "dst": "rb02", "loss": 0.5}},
                  {"at_s": 2, "kill": "rb02"},
                  {"at_s": 2, "for_s": 1, "isolate": "rb0[2-3]"})

    async def run() -> FaultInjector:
        inj, _, links, control = injector(tmp_path, faults)
        await inj.at_step(4)
        await inj.at_step(8)
        assert control.calls == [("kill", "rb02")]  # no pause, no second kill
        assert set(links.fault_overrides) == {"5"}
        return inj

    inj = asyncio.run(run())
    for fid in ("2", "3", "4"):
        record = inj.records[fid]
        assert record.outcome == "skipped", fid
        assert record.why == "rb02 is out of the run (killed by fault 1)", fid
    # an isolation of rb02 and rb03 goes on with the live one
    assert inj.records["5"].outcome == "applied" and inj.records["5"].targets == ("rb03",)
    assert transitions(tmp_path) == [("1", "applied", 4), ("2", "skipped", 8),
                                     ("3", "skipped", 8), ("4", "skipped", 8),
                                     ("5", "applied", 8)]
    assert [line["why"] for line in journal(tmp_path)][1:4] == \
        ["rb02 is out of the run (killed by fault 1)"] * 3


def test_a_kill_of_the_map_manager_fails_it_in_the_barrier(tmp_path: Path) -> None:
    async def run() -> tuple[StepBarrier, Containers]:
        inj, barrier, _, control = injector(tmp_path, plan({"at_s": 0, "kill": MM}))
        await inj.at_step(0)
        return barrier, control

    barrier, control = asyncio.run(run())
    assert barrier.failed == {MM: "killed by fault 1"} and control.calls == [("kill", MM)]


def test_a_kill_the_container_engine_refuses_is_failed_and_the_run_goes_on(
        tmp_path: Path) -> None:
    async def run() -> tuple[FaultInjector, StepBarrier]:
        inj, barrier, _, _ = injector(tmp_path, plan({"at_s": 0, "kill": "rb01"},
                                                     {"at_s": 0, "kill": "rb02"}),
                                      Containers(fail="kill"))
        await inj.at_step(0)
        return inj, barrier

    inj, barrier = asyncio.run(run())
    assert inj.records["1"].outcome == "failed"
    assert inj.records["1"].why == "RuntimeError: docker kill rb01: no such container"
    assert inj.records["2"].outcome == "failed"  # the next fault was still tried
    assert set(barrier.failed) == {"rb01", "rb02"}  # out of the run even so
    assert [o for _, o, _ in transitions(tmp_path)] == ["failed", "failed"]


# -- network faults -----------------------------------------------------------------------------

def test_a_partition_cuts_exactly_across_its_groups_until_it_heals(tmp_path: Path) -> None:
    faults = plan({"at_s": 1, "for_s": 1, "partition": [["rb01", "rb02"]]})  # steps [4, 8)
    side = {"rb01": 0, "rb02": 0, "rb03": 1, "rb04": 1}
    within = np.array([[a != b and side[a] == side[b] for b in ROBOTS] for a in ROBOTS])

    async def run() -> None:
        inj, _, links, _ = injector(tmp_path, faults)
        await inj.at_step(3)
        assert (links.snapshot().linked == EVERY_PAIR).all()
        await inj.at_step(4)
        snap = links.snapshot()
        assert (snap.linked == within).all()
        for a in ROBOTS:
            for b in ROBOTS:
                if a != b and side[a] != side[b]:
                    assert links.delta_q(a, b).cut and snap.delta_q(a, b).cut, (a, b)
                    assert snap.loss[ix(a), ix(b)] == 1.0
                    assert snap.bandwidth_bps[ix(a), ix(b)] == 0.0
        assert (links.linked() == within).all()
        assert ("rb01", "rb03") not in links.connected_pairs()
        assert ("rb01", "rb02") in links.connected_pairs()
        await inj.at_step(7)
        assert (links.snapshot().linked == within).all()
        await inj.at_step(8)
        assert (links.snapshot().linked == EVERY_PAIR).all()
        assert links.fault_overrides == {}

    asyncio.run(run())
    assert transitions(tmp_path) == [("1", "applied", 4), ("1", "healed", 8)]
    assert journal(tmp_path)[0]["groups"] == [["rb01", "rb02"], ["rb03", "rb04"]]


def test_a_user_override_on_a_cut_pair_survives_the_heal(tmp_path: Path) -> None:
    faults = plan({"at_s": 0, "for_s": 0.5, "partition": [["rb01"]]})  # steps [0, 2)
    mine = DeltaQ(loss=0.1, delay_ms=7.0, jitter_ms=1.0, bandwidth_bps=2e6)

    async def run() -> None:
        inj, _, links, _ = injector(tmp_path, faults)
        await inj.at_step(0)
        links.set_override("rb01", "rb03", mine)  # PUT /links while the partition holds
        snap = links.snapshot()
        assert not snap.linked[ix("rb01"), ix("rb03")]  # the fault still cuts it
        assert links.delta_q("rb01", "rb03").cut
        await inj.at_step(2)  # healed
        assert links.overrides == {("rb01", "rb03"): mine}
        assert links.delta_q("rb01", "rb03") == mine
        snap = links.snapshot()
        assert snap.delta_q("rb01", "rb03") == mine
        assert (snap.linked == EVERY_PAIR).all()

    asyncio.run(run())
    assert transitions(tmp_path) == [("1", "applied", 0), ("1", "healed", 2)]


def test_a_link_fault_with_only_delay_keeps_the_models_other_fields(tmp_path: Path) -> None:
    faults = plan({"at_s": 0, "for_s": 1, "link": {"src": "rb01", "dst": "rb02",
                                                   "delay_ms": 123.0}})
    i, j = ix("rb01"), ix("rb02")

    async def run() -> None:
        inj, _, links, _ = injector(tmp_path, faults)
        before = links.snapshot()
        await inj.at_step(0)
        after = links.snapshot()
        assert after.delay_ms[i, j] == 123.0 and before.delay_ms[i, j] != 123.0
        assert after.loss[i, j] == before.loss[i, j] < 0.5
        assert after.jitter_ms[i, j] == before.jitter_ms[i, j]
        assert after.bandwidth_bps[i, j] == before.bandwidth_bps[i, j] > 0
        assert after.linked[i, j]
        changed = np.zeros_like(EVERY_PAIR)
        changed[i, j] = True
        for name in ("loss", "jitter_ms", "bandwidth_bps", "linked"):
            assert (getattr(after, name) == getattr(before, name)).all(), name
        assert (after.delay_ms[~changed] == before.delay_ms[~changed]).all()  # not j → i
        dq = links.delta_q("rb01", "rb02")
        assert dq == after.delta_q("rb01", "rb02")
        assert dq.delay_ms == 123.0 and dq.loss == before.loss[i, j]
        assert links.delta_q("rb02", "rb01") == before.delta_q("rb02", "rb01")
        await inj.at_step(4)
        assert links.snapshot().delay_ms[i, j] == before.delay_ms[i, j]

    asyncio.run(run())
    assert transitions(tmp_path) == [("1", "applied", 0), ("1", "healed", 4)]


def test_a_link_fault_both_ways_sets_both_directions(tmp_path: Path) -> None:
    faults = plan({"at_s": 0, "link": {"src": "rb03", "dst": "rb04", "loss": 0.25,
                                       "both": True}})

    async def run() -> None:
        inj, _, links, _ = injector(tmp_path, faults)
        await inj.at_step(0)
        snap = links.snapshot()
        assert snap.loss[ix("rb03"), ix("rb04")] == snap.loss[ix("rb04"), ix("rb03")] == 0.25
        assert links.delta_q("rb04", "rb03").loss == 0.25
        assert snap.loss[ix("rb03"), ix("rb01")] < 0.25

    asyncio.run(run())


def test_an_isolation_cuts_the_robot_from_every_robot(tmp_path: Path) -> None:
    async def run() -> None:
        inj, _, links, _ = injector(tmp_path, plan({"at_s": 0, "for_s": 0.25,
                                                    "isolate": "rb02"}))
        await inj.at_step(0)
        linked = links.snapshot().linked
        expect = EVERY_PAIR.copy()
        expect[ix("rb02"), :] = expect[:, ix("rb02")] = False
        assert (linked == expect).all()
        await inj.at_step(1)
        assert (links.snapshot().linked == EVERY_PAIR).all()

    asyncio.run(run())


def test_silence_cuts_a_robots_row_and_column_in_snapshot_and_delta_q() -> None:
    links = table()
    links.silence(["rb03", "not-a-robot"])
    assert links.silenced == frozenset({"rb03"})
    snap = links.snapshot()
    expect = EVERY_PAIR.copy()
    expect[ix("rb03"), :] = expect[:, ix("rb03")] = False
    assert (snap.linked == expect).all()
    assert (snap.loss[ix("rb03"), :] == 1.0).all() and (snap.loss[:, ix("rb03")] == 1.0).all()
    assert (snap.bandwidth_bps[ix("rb03"), :] == 0).all()
    for other in ("rb01", "rb02", "rb04"):
        assert links.delta_q("rb03", other).cut and links.delta_q(other, "rb03").cut
        assert snap.delta_q("rb03", other).cut and snap.delta_q(other, "rb03").cut
        assert links.delta_q("rb03", other) == snap.delta_q("rb03", other)
    assert not links.delta_q("rb01", "rb02").cut
    assert "rb03" not in {p for pair in links.connected_pairs() for p in pair}
    # a user override does not bring a silenced robot back
    links.set_override("rb01", "rb03", DeltaQ(0.0, 1.0, 0.0, 1e6))
    assert links.delta_q("rb01", "rb03").cut and not links.snapshot().linked[0, ix("rb03")]
    links.silence([])
    assert links.snapshot().linked[ix("rb03"), ix("rb01")]


# -- pause --------------------------------------------------------------------------------------

def test_a_pause_freezes_then_thaws_after_for_s_wall_seconds(tmp_path: Path) -> None:
    async def run() -> FaultInjector:
        inj, _, _, control = injector(tmp_path, plan({"at_s": 0, "for_s": 0.05,
                                                      "pause": "rb03"}))
        loop = asyncio.get_running_loop()
        await inj.at_step(0)
        paused_at = loop.time()
        assert control.calls == [("pause", "rb03")]
        assert inj.records["1"].outcome == "applied"
        assert transitions(tmp_path) == [("1", "applied", 0)]
        await within(control.unpausing.wait(), 5, lambda: f"the thaw ({control.calls})")
        assert loop.time() - paused_at >= 0.05 - 1e-6, "thawed before for_s"
        await eventually(lambda: inj.records["1"].outcome == "healed", 5,
                         lambda: f"the thaw to be journalled ({inj.records['1']})")
        assert control.calls == control.done == [("pause", "rb03"), ("unpause", "rb03")]
        return inj

    inj = asyncio.run(run())
    assert inj.records["1"].outcome == "healed" and inj.records["1"].why is None
    assert transitions(tmp_path) == [("1", "applied", 0), ("1", "healed", 0)]


def test_close_during_a_pause_thaws_at_once_and_skips_what_never_came(tmp_path: Path) -> None:
    faults = plan({"at_s": 0, "for_s": 30, "pause": "rb03"},
                  {"at_s": 0, "for_s": 10, "partition": [["rb01"]]},
                  {"at_s": 25, "kill": "rb04"})

    async def run() -> tuple[FaultInjector, DeltaQTable, Containers]:
        inj, _, links, control = injector(tmp_path, faults)
        await inj.at_step(0)
        await inj.at_step(1)
        timer = inj._thaws["1"]
        await inj.close("stopped by the user")
        assert control.calls == [("pause", "rb03"), ("unpause", "rb03")]  # at once, not in 30 s
        await within(asyncio.gather(timer, return_exceptions=True), 5, "the timer to end")
        assert timer.cancelled(), "the 30 s timer is cancelled, not left to thaw again"
        assert not inj._thaws
        return inj, links, control

    inj, links, control = asyncio.run(run())
    assert ("kill", "rb04") not in control.calls
    pause, partition, kill = (inj.records[f] for f in ("1", "2", "3"))
    assert pause.outcome == "healed" and pause.why.startswith("the run ended")
    assert pause.why == "the run ended: stopped by the user"
    assert partition.outcome == "healed" and partition.why.startswith("the run ended")
    assert links.fault_overrides == {}
    assert kill.outcome == "skipped" and kill.why == "the run ended first: stopped by the user"
    assert transitions(tmp_path) == [("1", "applied", 0), ("2", "applied", 0),
                                     ("1", "healed", 1), ("2", "healed", 1),
                                     ("3", "skipped", 1)]


def test_close_while_a_thaw_is_under_way_still_ends_the_pause(tmp_path: Path) -> None:
    """The timer's thaw has asked for the unpause when the run ends: close() lets that unpause
    end (it is not cancelled half-way, nor asked twice) and returns only then, the pause healed
    by the timer's thaw. The engine's answer succeeds, so the one right outcome is ``healed``."""
    async def run() -> tuple[FaultInjector, Containers]:
        gate = asyncio.Event()
        inj, _, _, control = injector(tmp_path, plan({"at_s": 0, "for_s": 0.02,
                                                      "pause": "rb03"}),
                                      Containers(gate=gate))
        await inj.at_step(0)
        await within(control.unpausing.wait(), 5, "for_s to pass and the thaw to ask")
        assert inj.records["1"].outcome == "healing"
        closing = asyncio.create_task(inj.close("stopped by the user"))
        for _ in range(20):  # loop turns, not time: close() cannot end while the unpause waits
            await asyncio.sleep(0)
        assert not closing.done(), "close() returned while the unpause was under way"
        assert control.done == [("pause", "rb03")]
        gate.set()  # the engine answers
        await within(closing, 5, "close() once the unpause is done")
        return inj, control

    inj, control = asyncio.run(run())
    assert control.calls == control.done == [("pause", "rb03"), ("unpause", "rb03")]
    record = inj.records["1"]
    assert (record.outcome, record.why, record.healed_step) == ("healed", None, 0), record
    assert transitions(tmp_path) == [("1", "applied", 0), ("1", "healed", 0)]


def test_a_pause_the_container_engine_refuses_is_failed_and_never_thawed(
        tmp_path: Path) -> None:
    async def run() -> tuple[FaultInjector, Containers]:
        inj, _, _, control = injector(tmp_path, plan({"at_s": 0, "for_s": 0.02,
                                                      "pause": "rb03"}),
                                      Containers(fail="pause"))
        await inj.at_step(0)
        assert not inj._thaws, "a pause that was not made has no thaw to come"
        await inj.close("end")
        return inj, control

    inj, control = asyncio.run(run())
    assert control.calls == [("pause", "rb03")]
    assert inj.records["1"].outcome == "failed"
    assert transitions(tmp_path) == [("1", "failed", 0)]


# -- random targets -----------------------------------------------------------------------------

def test_the_same_seed_draws_the_same_picks_in_two_fresh_injectors(tmp_path: Path) -> None:
    items = ({"at_s": 0, "every_s": 0.5, "count": 3, "for_s": 0.25,
              "isolate": {"random": 2, "seed": 11}},)

    async def picks(where: Path) -> list[tuple[str, ...]]:
        where.mkdir()
        inj, _, _, _ = injector(where, plan(*items))
        for k in range(5):
            await inj.at_step(k)
        return [inj.records[f"1.{r}"].targets for r in (1, 2, 3)]

    first = asyncio.run(picks(tmp_path / "a"))
    second = asyncio.run(picks(tmp_path / "b"))
    assert first == second
    assert all(len(p) == 2 and set(p) <= set(ROBOTS) for p in first)
    assert [line["targets"] for line in journal(tmp_path / "a") if line["outcome"] == "applied"] \
        == [list(p) for p in first]


def test_different_seeds_draw_differently(tmp_path: Path) -> None:
    async def pick(seed: int) -> tuple[str, ...]:
        inj, _, _, _ = injector(tmp_path, plan({"at_s": 0, "for_s": 1,
                                                "isolate": {"random": 1, "seed": seed}}))
        await inj.at_step(0)
        return inj.records["1"].targets

    drawn = {asyncio.run(pick(seed)) for seed in range(20)}
    assert len(drawn) > 1 and all(len(p) == 1 for p in drawn)


def test_random_picks_avoid_held_and_failed_robots(tmp_path: Path) -> None:
    """rb01 is held by an isolation in force and rb02 has failed: whatever the seed, a pick of
    two among the robots is rb03 and rb04, and a pick of one is one of them."""
    async def pick(seed: int, n: int) -> tuple[str, ...]:
        inj, barrier, _, _ = injector(tmp_path, plan(
            {"at_s": 0, "for_s": 10, "isolate": "rb01"},
            {"at_s": 0.25, "kill": {"random": n, "seed": seed, "among": "rb*"}}))
        await inj.at_step(0)
        barrier.fail("rb02", "missed barrier 0")
        await inj.at_step(1)
        assert inj.records["2"].outcome == "applied"
        return inj.records["2"].targets

    for seed in range(12):
        assert asyncio.run(pick(seed, 2)) == ("rb03", "rb04"), seed
    ones = {asyncio.run(pick(seed, 1)) for seed in range(12)}
    assert ones <= {("rb03",), ("rb04",)} and len(ones) == 2


def test_a_random_pick_with_nobody_left_is_skipped(tmp_path: Path) -> None:
    async def run() -> FaultInjector:
        inj, barrier, _, _ = injector(tmp_path, plan(
            {"at_s": 0, "for_s": 10, "pause": "rb01"},
            {"at_s": 0.25, "kill": {"random": 1, "among": "rb0[1-2]"}}))
        await inj.at_step(0)
        barrier.fail("rb02", "connection closed")
        await inj.at_step(1)
        await inj.close("end")
        return inj

    inj = asyncio.run(run())
    assert inj.records["2"].outcome == "skipped"
    assert inj.records["2"].why == "no live space to pick that no fault holds"


# -- post -----------------------------------------------------------------------------------------

def test_a_posted_fault_without_at_s_is_planned_at_the_next_step(tmp_path: Path) -> None:
    async def run() -> None:
        inj, barrier, _, control = injector(tmp_path)
        [early] = inj.post([FaultModel(kill="rb04")])
        assert early.step == 0  # nothing gathered yet
        for k in range(6):
            await inj.at_step(k)
        assert control.calls == [("kill", "rb04")] and inj.records[early.id].applied_step == 0
        [now] = inj.post([FaultModel(kill="rb01")])
        [past] = inj.post([FaultModel(at_s=0.25, kill="rb02")])  # step 1 is past
        [later] = inj.post([FaultModel(at_s=2.5, kill="rb03")])
        assert (now.step, past.step, later.step) == (6, 6, 10)
        assert len({early.id, now.id, past.id, later.id}) == 4
        assert now.where is None
        await inj.at_step(6)
        assert set(barrier.failed) == {"rb04", "rb01", "rb02"}
        await inj.at_step(10)
        assert "rb03" in barrier.failed
        assert [r["where"] for r in inj.journal_json()] == ["api"] * 4

    asyncio.run(run())


def test_a_posted_fault_naming_an_unknown_space_is_rejected_naming_the_field(
        tmp_path: Path) -> None:
    inj, _, _, _ = injector(tmp_path)
    with pytest.raises(FaultRejected) as info:
        inj.post([FaultModel(kill="rb011")])
    assert info.value.problems == [(("kill",), "unknown space 'rb011': no SPACE defines it; "
                                     "did you mean 'rb01'?")]
    assert str(info.value).startswith("kill: unknown space 'rb011'")
    with pytest.raises(FaultRejected) as info:
        inj.post([FaultModel(kill="rb01"),
                  FaultModel(link={"src": "rb01", "dst": MM, "loss": 1.0})])
    [(loc, message)] = info.value.problems
    assert loc == (1, "link", "dst") and "'map_manager' is not a robot" in message
    assert inj.records == {}  # nothing of a rejected post is kept


def test_a_posted_pause_contradicting_a_planned_pause_is_rejected(tmp_path: Path) -> None:
    inj, _, _, _ = injector(tmp_path, plan({"at_s": 2, "for_s": 2, "pause": "rb01"}))  # [8, 16)
    with pytest.raises(FaultRejected) as info:
        inj.post([FaultModel(at_s=3, for_s=1, pause="rb01")])
    assert info.value.problems == [((), "contradicts fault 1: rb01 is paused twice at once")]
    with pytest.raises(FaultRejected):
        inj.post([FaultModel(at_s=3, kill="rb01")])  # killed while paused
    assert set(inj.records) == {"1"}
    [after] = inj.post([FaultModel(at_s=4, for_s=1, pause="rb01")])  # step 16: after it
    [other] = inj.post([FaultModel(at_s=3, for_s=1, pause="rb02")])
    assert set(inj.records) == {"1", after.id, other.id}


def test_two_posted_faults_contradicting_each_other_are_rejected(tmp_path: Path) -> None:
    inj, _, _, _ = injector(tmp_path)
    with pytest.raises(FaultRejected) as info:
        inj.post([FaultModel(at_s=1, for_s=2, partition=[["rb01"]]),
                  FaultModel(at_s=2, for_s=2, partition=[["rb02"]])])
    [(loc, message)] = info.value.problems
    assert loc == (1,) and "two partitions at once" in message


def test_a_posted_pause_on_a_robot_a_random_pause_holds_is_rejected(tmp_path: Path) -> None:
    async def run() -> tuple[FaultInjector, str]:
        inj, _, _, _ = injector(tmp_path, plan({"at_s": 0, "for_s": 30,
                                                "pause": {"random": 1, "seed": 1,
                                                          "among": "rb*"}}))
        await inj.at_step(0)
        [drawn] = inj.records["1"].targets
        return inj, drawn

    inj, drawn = asyncio.run(run())
    with pytest.raises(FaultRejected):
        inj.post([FaultModel(for_s=1, pause=drawn)])


def test_a_single_posted_fault_is_named_after_its_post(tmp_path: Path) -> None:
    inj, _, _, _ = injector(tmp_path)
    [first] = inj.post([FaultModel(kill="rb01")])
    [second] = inj.post([FaultModel(kill="rb02")])
    assert (first.id, second.id) == ("api1", "api2")
    several = inj.post([FaultModel(kill="rb03"), FaultModel(kill="rb04")])
    assert [f.id for f in several] == ["api3-1", "api3-2"]


def test_post_after_close_is_rejected(tmp_path: Path) -> None:
    async def run() -> FaultInjector:
        inj, _, _, _ = injector(tmp_path)
        await inj.at_step(0)
        await inj.close("time limit of 5 s reached")
        return inj

    inj = asyncio.run(run())
    with pytest.raises(FaultRejected) as info:
        inj.post([FaultModel(kill="rb01")])
    assert info.value.problems == [((), "the run is over")]
    assert inj.records == {}


# -- the journal ----------------------------------------------------------------------------------

def test_the_journal_has_one_json_line_per_transition_written_as_it_happens(
        tmp_path: Path) -> None:
    faults = plan({"at_s": 0, "for_s": 0.5, "partition": [["rb01", "rb02"]]},  # [0, 2)
                  {"at_s": 0.25, "kill": "rb03"},
                  {"at_s": 0.5, "for_s": 1, "link": {"src": "rb03", "dst": "rb04",
                                                     "loss": 0.5}},
                  {"at_s": 100, "kill": "rb04"})
    seen: list[int] = []

    async def run() -> FaultInjector:
        inj, _, _, _ = injector(tmp_path, faults)
        for k in range(3):
            await inj.at_step(k)
            seen.append(len((tmp_path / JOURNAL).read_text(encoding="utf-8").splitlines()))
        await inj.close("every robot arrived")
        return inj

    inj = asyncio.run(run())
    # step 0: 1 applied; step 1: 2 applied; step 2: 1 healed, 3 skipped (rb03 killed)
    assert seen == [1, 2, 4]
    lines = journal(tmp_path)
    assert [(line["fault"], line["outcome"], line["step"]) for line in lines] == [
        ("1", "applied", 0), ("2", "applied", 1), ("1", "healed", 2), ("3", "skipped", 2),
        ("4", "skipped", 2)]
    for line in lines:
        assert {"fault", "outcome", "step", "t", "wall", "kind", "description", "planned_step",
                "targets", "why"} <= set(line)
        assert line["t"] == pytest.approx(line["step"] * STEP_S)
    assert lines[0]["description"] == "partition rb01,rb02 | rb03,rb04"
    assert lines[2]["healed_step"] == 2
    assert "rb03 is out of the run (killed by fault 2)" in lines[3]["why"]
    assert lines[4]["why"] == "the run ended first: every robot arrived"
    assert [r["outcome"] for r in inj.journal_json()] == ["healed", "applied", "skipped",
                                                          "skipped"]


def test_without_a_journal_file_the_records_are_kept_in_memory(tmp_path: Path) -> None:
    events: list[dict] = []

    async def run() -> FaultInjector:
        inj = FaultInjector(plan({"at_s": 0, "kill": "rb01"}), StepBarrier(SPACES), table(),
                            Containers(), STEP_S, spaces=SPACES, robots=ROBOTS, map_manager=MM,
                            journal=None, publish=events.append)
        await inj.at_step(0)
        return inj

    inj = asyncio.run(run())
    assert inj.journal_json()[0]["outcome"] == "applied"
    assert [(e["event"], e["fault"], e["outcome"]) for e in events] == \
        [("fault", "1", "applied")]
    assert list(tmp_path.iterdir()) == []
