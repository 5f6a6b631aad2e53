"""``rune export DIR --mcap [OUT]``: a results folder as one MCAP file, from the folder alone.

The steps come from the view's own reader of the folder (:class:`~rune_master.view.replay.
Replay`: the master's steps, every robot's logged position and state, the links computed again
with the run's WLAN model, the moving obstacles), so the file shows what ``rune view`` shows;
the log lines and faults from the spaces' and the master's logs, read through the same
:class:`~rune_master.view.folder.Folder` (nothing outside the folder, no links, regular files
only); the plans from the master's ``plans.jsonl``. Messages are JSON with Foxglove's JSON
schemas (:mod:`.messages`), ``log_time`` = emulated t_k in nanoseconds, written in time order.

A partial folder (a run that failed, a log cut short, a space that left none) is written as far
as it goes, and every gap is a warning (:attr:`Exported.warnings`); only a folder with nothing to
draw (no ``run.json``, ``scenario.json`` or master's log, or none readable) is an
:class:`ExportError`.
"""

from __future__ import annotations

import heapq
import json
import math
import os
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from rune_master.results.plans import PLANS_FILE
from rune_master.view.folder import Folder, FolderError, JsonLines
from rune_master.view.foxglove import messages as fm
from rune_master.view.records import PLAN_LINE
from rune_master.view.replay import Replay

#: What the file is called in the results folder when no OUT is given.
MCAP_FILE = "run.mcap"
PROFILE = ""  # no ROS profile: JSON messages with JSON schemas
#: A space's log lines already drawn per step (positions, states), left out of /log.
STEP_LINE = re.compile(rb'^\{"event": ?"step"')

Message = tuple[int, int, str, dict]  # log_time ns, order within the time, topic, message


class ExportError(Exception):
    """Nothing could be written: the message names the file and what is wrong."""


@dataclass
class Exported:
    path: Path
    steps: int = 0
    messages: int = 0
    bytes: int = 0
    robots: int = 0
    emulated_s: float = 0.0
    warnings: list[str] = field(default_factory=list)


def default_out(folder: Path) -> Path:
    return Path(folder) / MCAP_FILE


def export_mcap(folder: Path, out: Path | None = None,
                warn: Callable[[str], None] | None = None) -> Exported:
    """Write ``folder``'s run to ``out`` (default ``folder/run.mcap``); each gap found is
    passed to ``warn`` as it is met and kept in the result."""
    out = Path(out) if out is not None else default_out(folder)
    done = Exported(out)

    def warning(text: str) -> None:
        done.warnings.append(text)
        if warn is not None:
            warn(text)

    try:
        replay = Replay(Path(folder))
    except FolderError as e:
        raise ExportError(f"{e} (nothing to export)") from None
    done.robots = len(replay.scene.robots)
    state, why = replay.run.state, replay.run.why
    if state == "failed":
        warning(f"{replay.dir.name('run.json')}: the run failed ({why}): the file ends where it "
                "did")
    elif state != "stopped":
        warning(f"{replay.dir.name('run.json')}: the run did not finish (state {state!r}): the "
                "file ends where its logs do")
    if replay.steps == 0:
        warning(f"{replay.dir.name(*replay.master_parts)}: no step (the run ended before its "
                "first step): the file has the scene's start only")
    _missing(replay, warning)
    tmp = out.with_name(f".{out.name}.part")
    try:
        with tmp.open("wb") as f:
            writer = _Channels(Writer(f, compression=CompressionType.ZSTD))
            writer.start()
            writer.metadata(replay)
            streams = [_steps(replay, done, warning), _master_events(replay, warning),
                       _plans(replay, warning), *_space_logs(replay, warning)]
            for log_time, _, topic, msg in heapq.merge(*streams, key=lambda m: (m[0], m[1])):
                writer.add(topic, log_time, msg)
            done.messages = writer.count
            _attachments(replay, writer, warning)
            writer.finish()
        os.replace(tmp, out)
    except BaseException:  # a half-written file is no export: nothing of it stays
        tmp.unlink(missing_ok=True)
        raise
    done.bytes = out.stat().st_size
    return done


class _Channels:
    """The MCAP writer with one schema and channel per topic, registered at first use."""

    def __init__(self, writer: Writer) -> None:
        self.w = writer
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.count = 0

    def start(self) -> None:
        self.w.start(profile=PROFILE, library="rune-testbed (mcap-python)")

    def channel(self, topic: str) -> int:
        cid = self.channels.get(topic)
        if cid is None:
            name = fm.topic_schema(topic)
            sid = self.schemas.get(name)
            if sid is None:
                sid = self.schemas[name] = self.w.register_schema(
                    name=name, encoding="jsonschema",
                    data=json.dumps(fm.schema(name)).encode())
            cid = self.channels[topic] = self.w.register_channel(
                topic=topic, message_encoding="json", schema_id=sid)
        return cid

    def add(self, topic: str, log_time: int, msg: dict) -> None:
        data = json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
        self.w.add_message(channel_id=self.channel(topic), log_time=log_time, data=data,
                           publish_time=log_time, sequence=self.count)
        self.count += 1

    def metadata(self, replay: Replay) -> None:
        run = _small_json(replay.dir, "run.json")
        meta = fm.metadata(run if isinstance(run, dict) else {})
        meta.setdefault("scenario", replay.scene.name)
        meta.setdefault("seed", str(replay.scenario.seed))
        meta["step_s"] = str(replay.scene.step_s)
        self.w.add_metadata("run", meta)

    def finish(self) -> None:
        self.w.finish()


def _small_json(folder: Folder, *parts: str) -> Any:
    """A JSON file of the folder as plain data (the view's models checked it already)."""
    return json.loads(_read_all(folder.open(*parts)))


def _read_all(fd: int) -> bytes:
    """Everything of an open file, which is then closed."""
    parts = []
    try:
        while chunk := os.read(fd, 1 << 20):
            parts.append(chunk)
    finally:
        os.close(fd)
    return b"".join(parts)


def _missing(replay: Replay, warning: Callable[[str], None]) -> None:
    logs = ("logs", replay.experiment)
    for r, parts in replay.robot_logs.items():
        if parts is None:
            warning(f"{replay.dir.name(*logs, r)}: no log of robot {r}: drawn at its source "
                    "throughout, no log lines")
    if replay.dir.find(f"{_map_manager(replay)}.jsonl", *logs, _map_manager(replay)) is None:
        warning(f"{replay.dir.name(*logs, _map_manager(replay))}: no log of the Map Manager: "
                "no arrivals, collisions or its log lines")
    if _plans_parts(replay) is None:
        warning(f"{replay.dir.name(PLANS_FILE)}: missing (a run before the plans were "
                "recorded): no planned trajectories")


def _map_manager(replay: Replay) -> str:
    logs = ("logs", replay.experiment)
    others = [d for d in replay.dir.dirs(*logs) if d not in replay.scene.index]
    return replay.run.map_manager or (others[0] if others else "map_manager")


def _plans_parts(replay: Replay) -> tuple[str, ...] | None:
    try:
        fd = replay.dir.open(PLANS_FILE)
    except FileNotFoundError:
        return None
    os.close(fd)
    return (PLANS_FILE,)


# -- the streams, each in time order --------------------------------------------------------
def _steps(replay: Replay, done: Exported, warning: Callable[[str], None]
           ) -> Iterator[Message]:
    scene = replay.scene
    watch = replay.master.watch
    overruns = 0
    try:
        for s in replay.each_step():
            rec, snap = s.record, s.snapshot
            t = rec.t
            log_time = fm.ns(t)
            overruns += rec.overrun
            yield log_time, 0, "/scene", fm.scene_update(scene, t, s.position, snap.state,
                                                          snap.links)
            yield log_time, 1, "/timing", fm.step_timing(t, rec.step, rec.overrun, overruns,
                                                         rec.late, rec.live, rec.arrived)
            if rec.link is not None and watch is not None:
                yield log_time, 2, "/deltaq", fm.link_deltaq(t, rec.step, watch.src, watch.dst,
                                                             rec.link.model_dump())
            done.steps += 1
            done.emulated_s = t
    except FolderError as e:
        warning(f"{e}: the steps end before it (step {done.steps} of {replay.steps})")


def _json_lines(log: JsonLines, warning: Callable[[str], None],
                skip: re.Pattern[bytes] | None = None) -> Iterator[tuple[int, dict]]:
    """Each JSON object line of a log with its line number; a line that is not one (or holds a
    NaN) is a warning and skipped, an unfinished last line silently so."""
    number, bad = 0, 0
    for _, line, last in log.lines():
        number += 1
        if skip is not None and skip.match(line):
            continue
        try:
            doc = json.loads(line, parse_constant=_no_constant)
        except ValueError:
            if not last and line.strip():
                bad += 1
                if bad == 1:
                    warning(f"{log.name}:{number}: not a JSON line: skipped")
            continue
        if isinstance(doc, dict):
            yield number, doc
        elif line.strip():
            bad += 1
    if bad > 1:
        warning(f"{log.name}: {bad} lines skipped in all")


def _no_constant(name: str) -> None:
    raise ValueError(f"{name} is not a number a log may hold")


def _time_of(doc: dict, step_s: float, last: float) -> float:
    """A log line's emulated time: its ``t``, else its step's, else the last line's."""
    t = doc.get("t")
    if isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t) and t >= 0:
        return max(last, float(t))
    k = doc.get("step")
    if isinstance(k, int) and not isinstance(k, bool) and k >= 0:
        return max(last, k * step_s)
    return last


def _space_logs(replay: Replay, warning: Callable[[str], None]) -> list[Iterator[Message]]:
    logs = ("logs", replay.experiment)
    found: list[tuple[str, tuple[str, ...]]] = [
        (r, parts) for r, parts in replay.robot_logs.items() if parts is not None]
    mm = _map_manager(replay)
    parts = replay.dir.find(f"{mm}.jsonl", *logs, mm)
    if parts is not None:
        found.insert(0, (mm, parts))
    return [_space_log(replay, space, p, warning) for space, p in found]


def _space_log(replay: Replay, space: str, parts: tuple[str, ...],
               warning: Callable[[str], None]) -> Iterator[Message]:
    try:
        log = JsonLines(replay.dir, *parts)
    except (FolderError, FileNotFoundError) as e:
        warning(f"{e}: its log lines are left out")
        return
    step_s, last = replay.scene.step_s, 0.0
    shown = "/".join(parts)
    try:
        for number, doc in _json_lines(log, warning, STEP_LINE):
            if doc.get("event") == "step":
                continue
            last = _time_of(doc, step_s, last)
            yield fm.ns(last), 5, "/log", fm.log(last, space, doc, shown, number)
    except FolderError as e:
        warning(f"{e}: the rest of {shown} is left out")
    finally:
        log.close()


def _master_events(replay: Replay, warning: Callable[[str], None]) -> Iterator[Message]:
    """The master's events that are not steps: faults on /faults, the others on /log, each at
    the time of the step before it (a fault at its own step's)."""
    try:
        log = JsonLines(replay.dir, *replay.master_parts)
    except (FolderError, FileNotFoundError) as e:
        warning(f"{e}: the master's events are left out")
        return
    step_s, last = replay.scene.step_s, 0.0
    shown = "/".join(replay.master_parts)
    try:
        for number, doc in _json_lines(log, warning):
            kind = doc.get("event")
            if kind == "step":
                last = _time_of(doc, step_s, last)
            elif kind == "fault":
                at = _time_of({"step": doc.get("step")}, step_s, last)
                yield fm.ns(at), 4, "/faults", fm.fault(at, doc)
            elif kind not in ("progress",):
                yield fm.ns(last), 5, "/log", fm.log(last, "master", doc, shown, number)
    except FolderError as e:
        warning(f"{e}: the rest of the master's events are left out")
    finally:
        log.close()


def _plans(replay: Replay, warning: Callable[[str], None]) -> Iterator[Message]:
    if _plans_parts(replay) is None:
        return
    log = JsonLines(replay.dir, PLANS_FILE)
    last = 0.0
    try:
        for offset, line, end in log.lines():
            rec = log.parse(PLAN_LINE, offset, line, end)
            if rec is None:
                continue
            last = max(last, rec.t)
            for robot, waypoints in rec.plans.items():
                if robot in replay.scene.index:
                    yield fm.ns(last), 3, fm.PLANS + robot, fm.plan(last, waypoints)
    except FolderError as e:
        warning(f"{e}: the plans after it are left out")
    finally:
        log.close()


def _attachments(replay: Replay, writer: _Channels, warning: Callable[[str], None]) -> None:
    """Packet captures the run left in its folder or its logs (``*.pcapng``), attached."""
    logs = ("logs", replay.experiment)
    where = [(), logs, *((*logs, d) for d in replay.dir.dirs(*logs))]
    for parts in where:
        try:
            names = [e for e in os.listdir(replay.dir.root.joinpath(*parts))
                     if e.endswith(".pcapng")]
        except OSError:
            continue
        for name in sorted(names):
            try:
                fd = replay.dir.open(*parts, name)
            except (FolderError, FileNotFoundError) as e:
                warning(f"{e}: not attached")
                continue
            writer.w.add_attachment(create_time=0, log_time=0, name="/".join((*parts, name)),
                                    media_type="application/vnd.tcpdump.pcap",
                                    data=_read_all(fd))
