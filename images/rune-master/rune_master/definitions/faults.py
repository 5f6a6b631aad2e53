"""Faults: what a researcher breaks, and when (a scenario's ``faults:`` list, or ``POST …/faults``).

The same three stages as the rest of the definitions, so the file and the API check alike:

1. :class:`FaultModel` (pydantic) is one item of the list and the body of ``POST …/faults``:
   ``at_s`` (snapped to a step; over REST, none is now), one kind (``kill``, ``pause``,
   ``partition``, ``isolate``, ``link``), ``for_s`` (heals by itself), ``every_s`` and
   ``count`` (repeated);
2. :func:`resolve_faults` checks it against the experiment's spaces (names, ``[lo-hi]`` ranges and
   glob patterns, as in the RUNE file) and expands repetitions into :class:`Fault` instances, each
   with its planned step;
3. :func:`contradictions` finds two faults that say different things of one target in one
   interval (two pauses, a kill inside a pause, two partitions, a link set two ways, a link that
   an isolation or partition cuts).

Time: ``at_s`` and ``for_s`` are emulated seconds (a step is Δ of them), except a pause's
``for_s``, which is wall-clock: while a robot the barrier waits for is frozen, emulated time
stands still, so only the wall clock can thaw it (under the barrier timeout the step waits;
past it the robot is failed, as any space that misses a barrier).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator

from rune_master.definitions.errors import Position, Problem
from rune_master.definitions.rune import select_spaces

KINDS = ("kill", "pause", "partition", "isolate", "link")
#: Kinds that act on the experiment network (robots only) rather than on a space's container.
NETWORK_KINDS = ("partition", "isolate", "link")

NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Name = Annotated[str, Field(min_length=1, max_length=200)]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class RandomTarget(_Body):
    """``{random: n, seed: s}``: n of the live spaces matching ``among``, drawn when applied."""

    random: int = Field(ge=1, le=1024, description="how many spaces to pick")
    seed: int = Field(0, ge=0, description="the choice's seed (each repetition draws anew)")
    among: Name | None = Field(None, description="a name, range or pattern to pick from; "
                               "none: every robot (the Map Manager only if named)")


Target = Name | RandomTarget


class LinkFault(_Body):
    """ΔQ forced on one ordered robot pair (or both directions); fields not given keep the
    model's value. The same override as ``PUT /links``, in a layer of its own."""

    src: Name
    dst: Name
    loss: float | None = Field(None, ge=0, le=1)
    delay_ms: float | None = Field(None, ge=0, le=60_000)
    jitter_ms: float | None = Field(None, ge=0, le=60_000)
    bandwidth_bps: float | None = Field(None, ge=0, le=1e11)
    both: bool = Field(False, description="dst → src as well")

    @model_validator(mode="after")
    def _some_field(self) -> LinkFault:
        if not self.fields():
            raise ValueError("give at least one of loss, delay_ms, jitter_ms, bandwidth_bps")
        return self

    def fields(self) -> dict[str, float]:
        return {k: v for k in ("loss", "delay_ms", "jitter_ms", "bandwidth_bps")
                if (v := getattr(self, k)) is not None}


class FaultModel(_Body):
    """One fault, as written in ``faults:`` or posted to ``…/faults``."""

    at_s: NonNegative | None = Field(None, description="emulated time, snapped to a step; "
                                     "required in a file, over REST none means now")
    for_s: Positive | None = Field(None, description="heals after this long (a pause: wall "
                                   "seconds; the others: emulated); none: until the end")
    every_s: Positive | None = Field(None, description="repeat this often (with count)")
    count: int = Field(1, ge=1, le=1000, description="how many times in all")
    kill: Target | None = Field(None, description="SIGKILL the space's container")
    pause: Target | None = Field(None, description="freeze the container (docker pause)")
    partition: list[Annotated[list[Name], Field(min_length=1)]] | None = Field(
        None, min_length=1, description="groups of robots; the unlisted robots are one more")
    isolate: Target | None = Field(None, description="cut the robot from every robot")
    link: LinkFault | None = None

    @model_validator(mode="after")
    def _one_kind(self) -> FaultModel:
        given = [k for k in KINDS if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of {', '.join(KINDS)}"
                             + (f" (got {', '.join(given)})" if given else ""))
        kind = given[0]
        if kind == "kill" and self.for_s is not None:
            raise ValueError("a kill does not heal: no for_s")
        if kind == "pause" and self.for_s is None:
            raise ValueError("a pause needs for_s (how long the container stays frozen)")
        if self.count > 1 and self.every_s is None:
            raise ValueError(f"count {self.count} needs every_s")
        if self.every_s is not None and self.for_s is not None and self.for_s > self.every_s:
            raise ValueError(f"for_s ({self.for_s:g}) is longer than every_s "
                             f"({self.every_s:g}): each repetition would overlap the next")
        return self

    @property
    def kind(self) -> str:
        return next(k for k in KINDS if getattr(self, k) is not None)


@dataclass(frozen=True)
class Random:
    """A random target as resolved: how many, the seed, the spaces to draw from."""

    count: int
    seed: int
    among: tuple[str, ...]


@dataclass(frozen=True)
class Fault:
    """One fault instance: a kind, a target, the step it is planned for."""

    id: str  # "3": the file's third fault; "3.2": its second repetition; "api1": posted
    kind: str
    step: int  # planned step (at_s snapped)
    for_s: float | None
    targets: tuple[str, ...] = ()  # kill, pause, isolate (empty while a random one is undrawn)
    random: Random | None = None
    groups: tuple[tuple[str, ...], ...] = ()  # partition, the unlisted robots as the last group
    link: LinkFault | None = None
    index: int = 0  # which item of its list (the file's, or one POST's)
    where: Position | None = None  # the item in the scenario file; None: posted
    repetition: int = 0

    def heal_step(self, step_s: float) -> int | None:
        """The step a network fault heals at (a pause heals by the wall clock)."""
        if self.for_s is None or self.kind in ("kill", "pause"):
            return None
        return self.step + max(1, math.ceil(self.for_s / step_s - 1e-9))

    def span(self, step_s: float) -> tuple[int, float]:
        """[first, last) step it is in force, for the contradiction check (a pause counts the
        steps its wall time would take in real time; a kill is one step)."""
        if self.kind == "kill":
            return self.step, self.step + 1
        if self.for_s is None:
            return self.step, math.inf
        return self.step, self.step + max(1, math.ceil(self.for_s / step_s - 1e-9))

    def cut_pairs(self, robots: Sequence[str]) -> set[tuple[str, str]]:
        """The ordered robot pairs a partition or isolation cuts."""
        if self.kind == "isolate":
            return {(a, b) for a in self.targets for b in robots if a != b} | \
                   {(b, a) for a in self.targets for b in robots if a != b}
        if self.kind == "partition":
            side = {r: g for g, group in enumerate(self.groups) for r in group}
            return {(a, b) for a in side for b in side if side[a] != side[b]}
        return set()

    def link_pairs(self) -> list[tuple[str, str]]:
        if self.link is None:
            return []
        pairs = [(self.link.src, self.link.dst)]
        return [*pairs, (self.link.dst, self.link.src)] if self.link.both else pairs

    def describe(self) -> str:
        if self.kind == "partition":
            return "partition " + " | ".join(",".join(g) for g in self.groups)
        if self.kind == "link":
            arrow = "↔" if self.link and self.link.both else "→"
            return f"link {self.link.src}{arrow}{self.link.dst}" if self.link else "link"
        if self.random is not None and not self.targets:
            return f"{self.kind} {self.random.count} at random"
        return f"{self.kind} {','.join(self.targets)}"


#: Where a problem is: the path inside one fault (``("pause",)``) and a message → a Problem.
Locate = Callable[[tuple[str | int, ...], str], Problem]


def resolve_faults(models: Sequence[FaultModel], *, spaces: Sequence[str],
                   robots: Sequence[str], map_manager: str, step_s: float,
                   locate: Callable[[int], Locate], now_step: int | None = None,
                   ids: Callable[[int], str] = lambda i: str(i + 1),
                   where: Callable[[int], Position | None] = lambda i: None
                   ) -> tuple[list[Fault], list[Problem]]:
    """Every model as its instances (repetitions expanded), and every problem found.

    ``locate(i)`` places a problem inside the i-th model; ``now_step`` is the step a fault
    without ``at_s`` happens at (a file needs ``at_s``; a posted one is never planned before it);
    ``ids(i)`` names the i-th (a file's: its number; ``.r`` is added for each repetition);
    ``where(i)`` is the i-th item's place in its file.
    """
    faults: list[Fault] = []
    problems: list[Problem] = []
    for i, model in enumerate(models):
        at = locate(i)
        before = len(problems)
        kind = model.kind
        if model.at_s is None and now_step is None:
            problems.append(at(("at_s",), "a fault in the scenario file needs at_s"))
            continue
        first = now_step if model.at_s is None else round(model.at_s / step_s)
        if now_step is not None:
            first = max(first, now_step)
        targets: tuple[str, ...] = ()
        rand: Random | None = None
        groups: tuple[tuple[str, ...], ...] = ()
        pool = robots if kind in NETWORK_KINDS else spaces
        value = getattr(model, kind)
        if kind in ("kill", "pause", "isolate"):
            if isinstance(value, RandomTarget):
                try:
                    among = select_spaces(value.among, pool) if value.among else list(robots)
                except ValueError as e:
                    problems.append(at((kind, "among"), _for_kind(e, value.among, kind, spaces)))
                    continue
                if value.random > len(among):
                    pool_text = f"{value.among!r} matches" if value.among else "there are"
                    problems.append(at((kind, "random"), f"{value.random} to pick, but "
                                       f"{pool_text} {len(among)}"))
                rand = Random(value.random, value.seed, tuple(among))
            else:
                try:
                    targets = tuple(select_spaces(value, pool))
                except ValueError as e:
                    problems.append(at((kind,), _for_kind(e, value, kind, spaces)))
        elif kind == "partition":
            groups, problem = _groups(model.partition or [], robots, spaces)
            if problem:
                problems.append(at(("partition", *problem[0]), problem[1]))
        else:
            link = model.link
            assert link is not None
            for end in ("src", "dst"):
                name = getattr(link, end)
                if name not in robots:
                    problems.append(at(("link", end), _not_robot(name, spaces, map_manager)))
            if link.src == link.dst:
                problems.append(at(("link", "dst"), f"a link from {link.src!r} to itself"))
        if len(problems) > before:
            continue
        every = model.every_s or 0.0
        for r in range(model.count):
            fid = ids(i) + (f".{r + 1}" if model.count > 1 else "")
            step = first + round(r * every / step_s)
            faults.append(Fault(fid, kind, step, model.for_s, targets, rand, groups,
                                model.link, i, where(i), r))
    return faults, problems


def _groups(partition: list[list[str]], robots: Sequence[str], spaces: Sequence[str]
            ) -> tuple[tuple[tuple[str, ...], ...], tuple[tuple[int | str, ...], str] | None]:
    """The partition's groups with the unlisted robots as one more, or the first problem."""
    seen: dict[str, int] = {}
    groups = []
    for g, group in enumerate(partition):
        names: list[str] = []
        for n, text in enumerate(group):
            try:
                chosen = select_spaces(text, robots)
            except ValueError as e:
                return (), ((g, n), _for_kind(e, text, "partition", spaces))
            for name in chosen:
                if name in seen:
                    return (), ((g, n), f"{name!r} is in group {seen[name] + 1} and group "
                                f"{g + 1}; a robot is on one side of a partition")
                seen[name] = g
                names.append(name)
        groups.append(tuple(names))
    rest = tuple(r for r in robots if r not in seen)
    if rest:
        groups.append(rest)
    if len(groups) < 2:
        return (), ((), "a partition needs two sides: these groups hold every robot in one")
    return tuple(groups), None


def _for_kind(e: ValueError, text: str, kind: str, spaces: Sequence[str]) -> str:
    if kind in NETWORK_KINDS and text in spaces:
        return f"{text!r} is not a robot ({kind} acts on the experiment network)"
    return str(e)


def _not_robot(name: str, spaces: Sequence[str], map_manager: str) -> str:
    if name == map_manager or name in spaces:
        return f"{name!r} is not a robot (a link fault acts on the experiment network)"
    return f"unknown robot {name!r}: no SPACE defines it"


def contradictions(new: Sequence[Fault], robots: Sequence[str], step_s: float,
                   locate: Callable[[int], Locate], held: Sequence[Fault] = ()
                   ) -> list[Problem]:
    """Two faults that say different things of one target in one interval: a problem at the
    later of ``new`` (``held``: faults already planned or in force, which are not re-checked).
    Random targets are drawn among spaces no fault holds, so they never clash."""
    out: list[Problem] = []
    ordered = sorted(new, key=lambda f: (f.step, f.id))
    for b_i, b in enumerate(ordered):
        for a in [*held, *ordered[:b_i]]:
            why = _clash(a, b, robots, step_s)
            if why:
                other = f"faults[{a.index}] (line {a.where.line})" if a.where \
                    else f"fault {a.id}"
                out.append(locate(b.index)((), f"contradicts {other}: {why}"))
                break
    return out


def _clash(a: Fault, b: Fault, robots: Sequence[str], step_s: float) -> str | None:
    (a0, a1), (b0, b1) = a.span(step_s), b.span(step_s)
    if not (a0 < b1 and b0 < a1):
        return None
    kinds = {a.kind, b.kind}
    common = set(a.targets) & set(b.targets)
    if kinds == {"pause"} and common:
        return f"{_one(common)} is paused twice at once"
    if kinds == {"pause", "kill"} and common:
        return f"{_one(common)} is killed while paused (the pause could not heal)"
    if kinds == {"partition"}:
        return "two partitions at once (heal one before the next)"
    if kinds == {"link"}:
        shared = set(a.link_pairs()) & set(b.link_pairs())
        fields = set(a.link.fields()) & set(b.link.fields()) if a.link and b.link else set()
        if shared and fields:
            src, dst = _one(shared)
            return f"{src}→{dst} {_one(fields)} is set by both"
    if "link" in kinds and kinds & {"isolate", "partition"}:
        link, cut = (a, b) if a.kind == "link" else (b, a)
        crossing = set(link.link_pairs()) & cut.cut_pairs(robots)
        if crossing:
            src, dst = _one(crossing)
            return f"{src}→{dst} is cut by the {cut.kind} and set by the link fault"
    return None


def _one(items: set) -> object:
    return sorted(items)[0]
