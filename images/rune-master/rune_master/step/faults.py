"""Faults injected into a running experiment, and their journal.

:class:`FaultInjector` is the step engine's hook (:class:`rune_master.step.engine.StepHook`): at
each step, after barrier k is gathered and before its ΔQ, it heals the faults due and applies
the ones planned for k, in the order they were planned. What each kind does:

* ``kill``: the space is failed in the barrier (so the run goes on without it at once, the
  same step whatever the engine's timing) and its container gets SIGKILL. A killed robot's
  radio goes silent and the Map Manager keeps it, stopped, as an obstacle; a killed Map Manager
  ends the run, failed.
* ``pause``: ``docker pause`` for ``for_s`` wall seconds (emulated time stands still while the
  barrier waits for it): under the barrier timeout the step waits, past it the space is failed.
* ``partition``, ``isolate``, ``link``: a layer of the ΔQ table's overrides
  (:meth:`DeltaQTable.set_fault`), the path ``PUT /links`` takes, so both shaper backends and
  every node see them; they cut the experiment network only (the management network carries
  the barrier and the Map Manager's round).

Every transition (``applied``, ``healed``, ``skipped``, ``failed``) is a line of
``faults.jsonl`` in the results folder, flushed at once, so a crash of the master keeps it.
A fault aimed at a space already out of the run is ``skipped``, not an error. When the run ends,
what is in force is healed (a frozen container could not be told to stop) and what never came is
``skipped``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rune_master.definitions.errors import Position, Problem
from rune_master.definitions.faults import (
    Fault,
    FaultModel,
    Locate,
    contradictions,
    resolve_faults,
)
from rune_master.step.barrier import StepBarrier
from rune_master.step.deltaq import DeltaQTable

#: What a link is, cut: as ``channel.deltaq.NO_LINK``, in the table's fields.
CUT = {"loss": 1.0, "bandwidth_bps": 0.0}

#: Act on one space's container: ("kill" | "pause" | "unpause", space).
ContainerControl = Callable[[str, str], Awaitable[None]]
Publish = Callable[[dict], None]


class FaultRejected(ValueError):
    """A posted fault that cannot be taken; ``problems`` are (location, message) pairs."""

    def __init__(self, problems: list[tuple[tuple[str | int, ...], str]]) -> None:
        super().__init__("; ".join(f"{'.'.join(map(str, loc))}: {m}" for loc, m in problems))
        self.problems = problems


@dataclass
class FaultRecord:
    """One fault's life, as ``GET …/faults`` shows it."""

    fault: Fault
    outcome: str = "planned"  # planned | applied | healed | skipped | failed
    targets: tuple[str, ...] = ()
    applied_step: int | None = None
    applied_wall: float | None = None
    healed_step: int | None = None
    why: str | None = None
    heal_at: int | None = None  # a network fault's healing step

    def as_json(self) -> dict:
        f = self.fault
        return {"id": f.id, "kind": f.kind, "description": f.describe(),
                "planned_step": f.step, "for_s": f.for_s, "targets": list(self.targets),
                "groups": [list(g) for g in f.groups] or None,
                "link": f.link.model_dump(exclude_none=True) if f.link else None,
                "outcome": self.outcome, "applied_step": self.applied_step,
                "applied_wall": self.applied_wall, "healed_step": self.healed_step,
                "why": self.why, "where": str(f.where) if f.where else "api"}


@dataclass
class FaultInjector:
    faults: Sequence[Fault]
    barrier: StepBarrier
    deltaq: DeltaQTable
    control: ContainerControl
    step_s: float
    spaces: Sequence[str]
    robots: Sequence[str]
    map_manager: str
    journal: Path | None  # faults.jsonl; None: kept in memory only
    publish: Publish = lambda event: None
    records: dict[str, FaultRecord] = field(default_factory=dict)
    step: int = -1  # the last step the injector has seen (gathered)
    _posted: int = 0
    _thaws: dict[str, asyncio.Task] = field(default_factory=dict)  # fault id → its thaw
    _closed: bool = False

    def __post_init__(self) -> None:
        for f in self.faults:
            self.records[f.id] = FaultRecord(f, targets=f.targets)

    # -- the engine's hook ------------------------------------------------------------------
    async def at_step(self, step: int) -> None:
        self.step = step
        for record in list(self.records.values()):
            if record.outcome == "applied" and record.heal_at is not None \
                    and record.heal_at <= step:
                self._heal_network(record, step)
        for record in sorted(self._due(step), key=lambda r: (r.fault.step, r.fault.id)):
            await self._apply(record, step)

    def _due(self, step: int) -> list[FaultRecord]:
        return [r for r in self.records.values() if r.outcome == "planned" and r.fault.step <= step]

    # -- applying ---------------------------------------------------------------------------
    async def _apply(self, record: FaultRecord, step: int) -> None:
        f = record.fault
        if f.random is not None:
            record.targets = self._draw(f)
            if not record.targets:
                self._end(record, "skipped", step, "no live space to pick that no fault holds")
                return
        if f.kind in ("kill", "pause", "isolate"):
            live = tuple(t for t in record.targets if t in self.barrier.live)
            if not live:
                self._end(record, "skipped", step, self._out_of_run(record.targets))
                return
            record.targets = live
        try:
            if f.kind == "kill":
                for space in record.targets:
                    self.barrier.fail(space, f"killed by fault {f.id}", announced=True)
                    await self.control("kill", space)
                self._applied(record, step)  # a kill never heals
            elif f.kind == "pause":
                for space in record.targets:
                    await self.control("pause", space)
                self._applied(record, step)
                self._schedule_thaw(record)
            else:
                pairs = self._pairs(record)
                if pairs is None:
                    return
                self.deltaq.set_fault(f.id, pairs)
                record.heal_at = f.heal_step(self.step_s)
                self._applied(record, step)
        except Exception as e:  # the fault could not be made: said, and the run goes on
            self._end(record, "failed", step, f"{type(e).__name__}: {e}")

    def _pairs(self, record: FaultRecord) -> dict[tuple[str, str], dict[str, float]] | None:
        f = record.fault
        if f.kind == "link":
            record.targets = (f.link.src, f.link.dst)
            ends = [e for e in record.targets if e not in self.barrier.live]
            if ends:
                self._end(record, "skipped", self.step, self._out_of_run(ends))
                return None
            return {pair: f.link.fields() for pair in f.link_pairs()}
        if f.kind == "isolate":
            drawn = dataclasses.replace(f, targets=record.targets)  # the live, the drawn
            return {pair: CUT for pair in drawn.cut_pairs(self.robots)}
        return {pair: CUT for pair in f.cut_pairs(self.robots)}

    def _draw(self, f: Fault) -> tuple[str, ...]:
        """The random pick: among the live spaces no fault in force holds, by the fault's seed
        and repetition (the same seed, the same picks, in the same run)."""
        assert f.random is not None
        held = {t for r in self.records.values() if r.outcome == "applied" for t in r.targets}
        pool = sorted(s for s in f.random.among if s in self.barrier.live and s not in held)
        if not pool:
            return ()
        rng = np.random.default_rng([f.random.seed, f.repetition])
        picked = rng.choice(len(pool), size=min(f.random.count, len(pool)), replace=False)
        return tuple(pool[i] for i in sorted(picked.tolist()))

    def _schedule_thaw(self, record: FaultRecord) -> None:
        assert record.fault.for_s is not None

        async def thaw() -> None:
            await asyncio.sleep(record.fault.for_s or 0.0)
            await self._thaw(record)

        fid = record.fault.id
        task = asyncio.get_running_loop().create_task(thaw(), name=f"thaw {fid}")
        self._thaws[fid] = task
        task.add_done_callback(lambda _: self._thaws.pop(fid, None))

    async def _thaw(self, record: FaultRecord, why: str | None = None) -> None:
        if record.outcome != "applied":
            return
        record.outcome = "healing"  # once, whoever comes first (the timer or the end)
        # the step the thaw was made at: the engine's answer may come steps later (the thawed
        # robot arrives, and a late run catches up, before the daemon replies under load)
        step = self.step
        problems = []
        for space in record.targets:
            try:
                await self.control("unpause", space)
            except Exception as e:
                problems.append(f"{space}: {type(e).__name__}: {e}")
        if problems:
            self._end(record, "failed", step, "thaw: " + "; ".join(problems))
        else:
            self._end(record, "healed", step, why)

    def _heal_network(self, record: FaultRecord, step: int, why: str | None = None) -> None:
        self.deltaq.clear_fault(record.fault.id)
        self._end(record, "healed", step, why)

    # -- the journal ------------------------------------------------------------------------
    def _applied(self, record: FaultRecord, step: int) -> None:
        record.outcome, record.applied_step, record.applied_wall = "applied", step, time.time()
        self._write(record, "applied")

    def _end(self, record: FaultRecord, outcome: str, step: int, why: str | None) -> None:
        record.outcome, record.why = outcome, why
        if outcome == "healed":
            record.healed_step = step
        self._write(record, outcome)

    def _write(self, record: FaultRecord, outcome: str) -> None:
        line = {"fault": record.fault.id, "outcome": outcome, "step": self.step,
                "t": round(max(self.step, 0) * self.step_s, 6), "wall": time.time(),
                **{k: v for k, v in record.as_json().items() if k not in ("id", "outcome")}}
        self.publish({"event": "fault", **line})
        if self.journal is not None:
            self.journal.parent.mkdir(parents=True, exist_ok=True)
            with self.journal.open("a", encoding="utf-8") as f:
                f.write(json.dumps(line) + "\n")
                f.flush()

    def _out_of_run(self, spaces: Sequence[str]) -> str:
        return "; ".join(f"{s} is out of the run ({self.barrier.failed.get(s, 'not live')})"
                         for s in spaces)

    # -- REST -------------------------------------------------------------------------------
    def post(self, models: Sequence[FaultModel]) -> list[Fault]:
        """Faults posted while the run goes: checked like the file's, against what is planned
        or in force; planned no earlier than the next step. FaultRejected names the field."""
        if self._closed:
            raise FaultRejected([((), "the run is over")])
        problems: list[tuple[tuple[str | int, ...], str]] = []

        def locate(i: int) -> Locate:
            def at(loc: tuple[str | int, ...], message: str) -> Problem:
                problems.append((((i,) if len(models) > 1 else ()) + loc, message))
                return Problem(Position("POST faults", 1, 1), message)
            return at

        self._posted += 1
        post = f"api{self._posted}"
        faults, _ = resolve_faults(
            models, spaces=self.spaces, robots=self.robots, map_manager=self.map_manager,
            step_s=self.step_s, locate=locate, now_step=self.step + 1,
            ids=lambda i: post if len(models) == 1 else f"{post}-{i + 1}")
        # what is planned or in force, with the targets a random one drew
        held = [dataclasses.replace(r.fault, targets=r.targets) for r in self.records.values()
                if r.outcome in ("planned", "applied", "healing")]
        contradictions(faults, self.robots, self.step_s, locate, held)
        if problems:
            raise FaultRejected(problems)
        for f in faults:
            self.records[f.id] = FaultRecord(f, targets=f.targets)
        return faults

    def journal_json(self) -> list[dict]:
        return [r.as_json() for r in self.records.values()]

    def in_force(self) -> list[str]:
        """``"3: pause rb09"`` for every fault applied and not healed (a kill stays)."""
        return [f"{r.fault.id}: {dataclasses.replace(r.fault, targets=r.targets).describe()}"
                for r in self.records.values() if r.outcome in ("applied", "healing")]

    # -- the end ----------------------------------------------------------------------------
    async def close(self, why: str) -> None:
        """The run is over: thaw what is frozen, heal the network faults, skip the rest."""
        self._closed = True
        for fid, task in list(self._thaws.items()):
            if self.records[fid].outcome == "healing":  # its unpause is under way: let it end
                await asyncio.gather(task, return_exceptions=True)
            else:
                task.cancel()
        for record in list(self.records.values()):
            if record.outcome == "applied" and record.fault.kind == "pause":
                await self._thaw(record, f"the run ended: {why}")
            elif record.outcome == "applied" and record.fault.kind in ("partition", "isolate",
                                                                         "link"):
                self._heal_network(record, self.step, f"the run ended: {why}")
            elif record.outcome == "planned":
                self._end(record, "skipped", self.step, f"the run ended first: {why}")
