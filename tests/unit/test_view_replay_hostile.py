"""``rune view`` over malformed and hostile results folders: a clear error naming the file (and
the line, in a log), never a traceback, never a hang, never a read outside the folder, never a
bare ``NaN`` in an answer.

Each case takes a good folder (a synthetic scenario 2 run of :data:`STEPS` steps,
:func:`view_support.write_run`) and breaks one thing (the breaking returns the line it broke,
if it broke one), and says what must come of it:

* :class:`AtStart` — ``Replay`` refuses the folder (``rune view`` prints ``rune view: FILE:
  what`` and exits 1): a ``ResultsError`` whose message starts with the file (and the line);
* :class:`InWindow` — the folder opens, and the window that reads the bad line (a robot's log is
  read a window at a time) answers 500 with JSON naming the file and the line, the window after
  it too if its first steps reach back to the line; every other window answers 200;
* :class:`Accepted` — nothing the replay reads is wrong (a torn last line, an empty log, junk
  where the replay never looks): every window answers 200.

Every 200 is parsed by a strict JSON parser (``NaN`` and ``Infinity`` refused), and each case
is answered within :data:`LIMIT_S`.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from view_support import PAIR, write_run

from rune_master.control.view_routes import replay_app
from rune_master.results import ResultsError
from rune_master.view.folder import MAX_JSON_BYTES, MAX_LINE_BYTES
from rune_master.view.replay import Replay

TOKEN = "hostile-token-1"
EXP = "eview0001"
STEPS = 300
WINDOW = 64  # five windows: a bad line late in a robot's log is met by its window only
LIMIT_S = 2.0
LOGS = f"logs/{EXP}"
MASTER = f"{LOGS}/master.jsonl"
MM = f"{LOGS}/map_manager/map_manager.jsonl"
RB01 = f"{LOGS}/rb01/rb01.jsonl"
NAN, INF = math.nan, math.inf

Breaking = Callable[[Path], int | None]


@dataclass(frozen=True)
class AtStart:
    file: str  # below the folder
    says: str
    line: bool | int = False  # the message names the line broken (True), or this line


@dataclass(frozen=True)
class InWindow:
    file: str
    step: int  # the robot's step whose line is bad (its window: that of frame step + 1)
    says: str


@dataclass(frozen=True)
class Accepted:
    steps: int | None = STEPS


def strict_json(body: bytes) -> object:
    def refuse(name: str) -> None:
        raise ValueError(f"not JSON: {name}")

    return json.loads(body, parse_constant=refuse)


# -- ways to break a folder (each returns the line it broke, or None) -------------------------
def write(rel: str, data: bytes | str) -> Breaking:
    def go(folder: Path) -> int:
        (folder / rel).write_bytes(data if isinstance(data, bytes) else data.encode())
        return 1
    return go


def edit_json(rel: str, change: Callable[[dict], object]) -> Breaking:
    def go(folder: Path) -> None:
        doc = json.loads((folder / rel).read_text())
        change(doc)
        (folder / rel).write_text(json.dumps(doc))  # NaN written bare, as json.dumps does
    return go


def robot0(change: Callable[[dict], object]) -> Breaking:
    return edit_json("scenario.json", lambda d: change(d["robots"][0]))


def index_of(lines: list[bytes], event: str, step: int | None) -> int:
    for i, raw in enumerate(lines):
        e = json.loads(raw) if raw.strip() else {}
        if e.get("event") == event and (step is None or e.get("step") == step):
            return i
    raise AssertionError(f"no {event} {step}")


def replace(rel: str, step: int | None, new: Callable[[dict], bytes | str],
            event: str = "step") -> Breaking:
    """The log's ``event`` line of ``step`` (None: its first) replaced by ``new(its object)``."""
    def go(folder: Path) -> int:
        lines = (folder / rel).read_bytes().split(b"\n")
        at = index_of(lines, event, step)
        got = new(json.loads(lines[at]))
        lines[at] = got if isinstance(got, bytes) else got.encode()
        (folder / rel).write_bytes(b"\n".join(lines))
        return at + 1
    return go


def fields(**changed: object) -> Callable[[dict], str]:
    return lambda e: json.dumps({**e, **changed})


def insert_after(rel: str, step: int, text: bytes) -> Breaking:
    def go(folder: Path) -> int:
        lines = (folder / rel).read_bytes().split(b"\n")
        at = index_of(lines, "step", step) + 1
        (folder / rel).write_bytes(b"\n".join([*lines[:at], text, *lines[at:]]))
        return at + 1
    return go


def remove(rel: str) -> Breaking:
    return lambda folder: (folder / rel).unlink()


def to_dir(rel: str) -> Breaking:
    def go(folder: Path) -> None:
        (folder / rel).unlink()
        (folder / rel).mkdir()
    return go


def to_fifo(rel: str) -> Breaking:
    def go(folder: Path) -> None:
        (folder / rel).unlink()
        os.mkfifo(folder / rel)
    return go


def to_link(rel: str, target: str) -> Breaking:
    def go(folder: Path) -> None:
        path = folder / rel
        shutil.rmtree(path) if path.is_dir() else path.unlink()
        path.symlink_to(target)
    return go


def truncate(rel: str, fraction: float) -> Breaking:
    def go(folder: Path) -> None:
        data = (folder / rel).read_bytes()
        (folder / rel).write_bytes(data[:int(len(data) * fraction)])
    return go


def both(*breakings: Breaking) -> Breaking:
    return lambda folder: [b(folder) for b in breakings][-1]


GARBAGE = bytes(range(256)) * 40  # binary: every byte value, newlines among them
MOVING = b'"state": "moving"'

CASES: list[tuple[str, Breaking, AtStart | InWindow | Accepted]] = [
    # run.json
    ("run.json missing", remove("run.json"), AtStart("run.json", "missing")),
    ("run.json empty", write("run.json", b""), AtStart("run.json", "empty")),
    ("run.json a list", write("run.json", "[1, 2]"), AtStart("run.json", "not a JSON object")),
    ("run.json binary", write("run.json", GARBAGE), AtStart("run.json", "not JSON", line=True)),
    ("run.json truncated", truncate("run.json", 0.5), AtStart("run.json", "not JSON", line=1)),
    ("run.json not UTF-8", write("run.json", b'{"experiment": "e\xff"}'),
     AtStart("run.json", "not JSON", line=True)),
    ("run.json without experiment", edit_json("run.json", lambda d: d.pop("experiment")),
     AtStart("run.json", "experiment: field required")),
    ("run.json experiment a number", edit_json("run.json", lambda d: d.update(experiment=5)),
     AtStart("run.json", "experiment: input should be a valid string")),
    ("run.json experiment ../../etc",
     edit_json("run.json", lambda d: d.update(experiment="../../etc")),
     AtStart("run.json", "experiment: not a space's name")),
    ("run.json map_manager /etc", edit_json("run.json", lambda d: d.update(map_manager="/etc")),
     AtStart("run.json", "map_manager: not a space's name")),
    ("run.json why NaN", edit_json("run.json", lambda d: d.update(why=NAN)),
     AtStart("run.json", "why: input should be a valid string")),
    ("run.json a folder", to_dir("run.json"), AtStart("run.json", "a folder, not a regular")),
    ("run.json a FIFO", to_fifo("run.json"), AtStart("run.json", "a FIFO, not a regular")),
    ("run.json a link to /etc/passwd", to_link("run.json", "/etc/passwd"),
     AtStart("run.json", "a symbolic link")),
    ("run.json of 16 MiB", write("run.json", b" " * (MAX_JSON_BYTES + 1)),
     AtStart("run.json", "more than")),
    # scenario.json
    ("scenario.json missing, run.json naming /etc/passwd",
     both(remove("scenario.json"),
          edit_json("run.json", lambda d: d.update(scenario_file="/etc/passwd"))),
     AtStart("scenario.json", "missing (run.json's scenario_file '/etc/passwd' is not read")),
    ("scenario.json robot id ../../..", robot0(lambda r: r.update(id="../../../etc/passwd")),
     AtStart("scenario.json", "robots[0].id: not a space's name")),
    ("scenario.json radius NaN", robot0(lambda r: r.update(radius=NAN)),
     AtStart("scenario.json", "robots[0].radius: input should be a finite number")),
    ("scenario.json source 1e308", robot0(lambda r: r.update(source=[1e308, 0.0])),
     AtStart("scenario.json", "robots[0].source[0]: input should be less than or equal")),
    ("scenario.json source a string", robot0(lambda r: r.update(source="here")),
     AtStart("scenario.json", "robots[0].source: input should be a valid array")),
    ("scenario.json robots a string", edit_json("scenario.json", lambda d: d.update(robots="x")),
     AtStart("scenario.json", "robots: input should be a valid array")),
    ("scenario.json without environment",
     edit_json("scenario.json", lambda d: d.pop("environment")),
     AtStart("scenario.json", "environment: field required")),
    ("scenario.json unknown radio standard",
     edit_json("scenario.json", lambda d: d["environment"]["radio"].update(standard="z")),
     AtStart("scenario.json", "unknown WLAN standard")),
    ("scenario.json a robot twice",
     edit_json("scenario.json", lambda d: d["robots"].append(dict(d["robots"][0]))),
     AtStart("scenario.json", "'rb01' twice")),
    ("scenario.json seed negative", edit_json("scenario.json", lambda d: d.update(seed=-1)),
     AtStart("scenario.json", "seed: input should be greater than or equal to 0")),
    ("scenario.json step_ms 0", edit_json("scenario.json", lambda d: d.update(step_ms=0)),
     AtStart("scenario.json", "step_ms: input should be greater than or equal to 1")),
    ("scenario.json 2,000 robots", edit_json("scenario.json", lambda d: d.update(
        robots=[{**d["robots"][0], "id": f"r{i}"} for i in range(2000)])),
     AtStart("scenario.json", "robots: list should have at most 1024 items")),
    ("scenario.json an obstacle at speed 0", edit_json("scenario.json", lambda d: d.update(
        obstacles=[{"id": "o", "shape": {"kind": "circle", "radius": 1.0},
                    "position": [0.0, 0.0], "priority": None,
                    "motion": {"waypoints": [[1.0, 1.0]], "speed": 0.0, "loop": True}}])),
     AtStart("scenario.json", "obstacles[0].motion.speed: input should be greater than 0")),
    # the folder's layout
    ("logs missing", lambda folder: shutil.rmtree(folder / "logs"), AtStart(LOGS, "missing")),
    ("master.jsonl missing", remove(MASTER), AtStart(MASTER, "missing")),
    ("master.jsonl a folder", to_dir(MASTER), AtStart(MASTER, "a folder, not a regular")),
    ("master.jsonl a FIFO", to_fifo(MASTER), AtStart(MASTER, "a FIFO, not a regular")),
    ("the experiment's logs a link to /etc", to_link(LOGS, "/etc"),
     AtStart(LOGS, "a symbolic link")),
    ("a robot's log a link to /etc/passwd", to_link(RB01, "/etc/passwd"),
     AtStart(RB01, "a symbolic link")),
    ("a robot's folder a link to ../../..", to_link(f"{LOGS}/rb01", "../../.."),
     AtStart(f"{LOGS}/rb01", "a symbolic link")),
    ("a robot's log a folder", to_dir(RB01), AtStart(RB01, "a folder, not a regular")),
    ("a robot's log a FIFO", to_fifo(RB01), AtStart(RB01, "a FIFO, not a regular")),
    # the master's log, read whole at start-up
    ("master.jsonl binary", write(MASTER, GARBAGE), AtStart(MASTER, "not JSON", line=True)),
    ("master.jsonl not UTF-8", replace(MASTER, 7, lambda e: b'{"event": "st\xffep"}'),
     AtStart(MASTER, "not JSON: invalid unicode", line=True)),
    ("master.jsonl step a string", replace(MASTER, 9, fields(step="9")),
     AtStart(MASTER, "step: input should be a valid integer (got '9')", line=True)),
    ("master.jsonl t NaN", replace(MASTER, 11, fields(t=NAN)),
     AtStart(MASTER, "t: input should be a finite number (got nan)", line=True)),
    ("master.jsonl wall Infinity", replace(MASTER, 12, fields(wall=INF)),
     AtStart(MASTER, "wall: input should be a finite number (got inf)", line=True)),
    ("master.jsonl step 10**30", replace(MASTER, 13, fields(step=10**30)),
     AtStart(MASTER, "step: input should be less than or equal to 2147483647", line=True)),
    ("master.jsonl steps out of order", replace(MASTER, 14, fields(step=2)),
     AtStart(MASTER, "step 2 after step 13: the master's steps increase", line=True)),
    ("master.jsonl a line a list", replace(MASTER, 15, lambda e: "[1, 2, 3]"),
     AtStart(MASTER, "not a JSON object (got [1, 2, 3])", line=True)),
    ("master.jsonl watched loss NaN",
     replace(MASTER, 16, lambda e: json.dumps({**e, "link": {**e["link"], "loss": NAN}})),
     AtStart(MASTER, "link.loss: input should be a finite number", line=True)),
    ("master.jsonl watched delay missing",
     replace(MASTER, 17, lambda e: json.dumps({**e, "link": {"loss": 0.0}})),
     AtStart(MASTER, "link.delay_ms: field required", line=True)),
    ("master.jsonl overrun 'yes'", replace(MASTER, 18, fields(overrun="yes")),
     AtStart(MASTER, "overrun: input should be a valid boolean", line=True)),
    ("master.jsonl a line of 1 MiB", insert_after(MASTER, 19, b"x" * (MAX_LINE_BYTES + 10)),
     AtStart(MASTER, "a line longer than", line=True)),
    ("master.jsonl a fault's targets a string", insert_after(
        MASTER, 20, b'{"event": "fault", "fault": "1", "outcome": "applied", "step": 21, '
                    b'"kind": "isolate", "targets": "rb01"}'),
     AtStart(MASTER, "fault.targets: input should be a valid array", line=True)),
    ("master.jsonl a state a number", insert_after(MASTER, 22, b'{"event": "state", '
                                                               b'"state": 3}'),
     AtStart(MASTER, "state.state: input should be a valid string", line=True)),
    ("master.jsonl truncated mid-line", truncate(MASTER, 0.5), Accepted(steps=None)),
    ("master.jsonl blank lines", insert_after(MASTER, 5, b"\n\n   \n"), Accepted()),
    ("master.jsonl an event of another kind", insert_after(MASTER, 6, b'{"event": "odd"}'),
     Accepted()),
    ("master.jsonl empty", write(MASTER, b""), Accepted(steps=0)),
    # the Map Manager's log: its arrival, robot_out and collision lines are read
    ("map_manager an arrival's robot a number",
     insert_after(MM, 3, b'{"event": "arrival", "step": 3, "robot": 1}'),
     AtStart(MM, "arrival.robot: input should be a valid string", line=True)),
    ("map_manager a collision at step -3",
     insert_after(MM, 4, b'{"event": "collision", "step": -3}'),
     AtStart(MM, "collision.step: input should be greater than or equal to 0", line=True)),
    ("map_manager junk where the replay does not look", insert_after(MM, 6, GARBAGE[:250]),
     Accepted()),
    ("map_manager missing", lambda folder: shutil.rmtree(folder / LOGS / "map_manager"),
     Accepted()),
    # a robot's log, read a window at a time
    ("rb01 position NaN", replace(RB01, 250, fields(position=[NAN, 0.0])),
     InWindow(RB01, 250, "position[0]: input should be a finite number (got nan)")),
    ("rb01 position -Infinity", replace(RB01, 70, fields(position=[0.0, -INF])),
     InWindow(RB01, 70, "position[1]: input should be a finite number (got -inf)")),
    ("rb01 position 1e300", replace(RB01, 130, fields(position=[1e300, 0.0])),
     InWindow(RB01, 130, "position[0]: input should be less than or equal to 1000000")),
    ("rb01 position a string", replace(RB01, 5, fields(position="north")),
     InWindow(RB01, 5, "position: input should be a valid array")),
    ("rb01 position of one number", replace(RB01, 135, fields(position=[1.0])),
     InWindow(RB01, 135, "position: list should have at least 2 items")),
    ("rb01 not UTF-8", replace(RB01, 200, lambda e: json.dumps(e).encode().replace(
        MOVING, b'"state": "mov\xffing"')), InWindow(RB01, 200, "not JSON: invalid unicode")),
    ("rb01 a line of binary", replace(RB01, 150, lambda e: GARBAGE[11:500]),
     InWindow(RB01, 150, "not JSON")),
    ("rb01 state a number", replace(RB01, 100, fields(state=5)),
     InWindow(RB01, 100, "state: input should be a valid string (got 5)")),
    ("rb01 step a float", replace(RB01, 260, fields(step=260.5)),
     InWindow(RB01, 260, "step: input should be a valid integer")),
    ("rb01 a line a number", replace(RB01, 280, lambda e: "42"),
     InWindow(RB01, 280, "not a JSON object (got 42)")),
    ("rb01 steps out of order", replace(RB01, 68, fields(step=3)),
     InWindow(RB01, 68, "step 3 after step 67: a space logs its steps in order")),
    ("rb01 NaN where the replay does not read",
     replace(RB01, 40, fields(velocity=[NAN, INF])), Accepted()),
    ("rb01 without a position", replace(RB01, 33, lambda e: json.dumps(
        {k: v for k, v in e.items() if k != "position"})), Accepted()),
    ("rb01 an unknown state", replace(RB01, 34, fields(state="docking")), Accepted()),
    ("rb01 empty", write(RB01, b""), Accepted()),
    ("rb01 truncated mid-line", truncate(RB01, 0.7), Accepted()),
    ("rb01 missing", lambda folder: shutil.rmtree(folder / LOGS / "rb01"), Accepted()),
]


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    return write_run(tmp_path_factory.mktemp("good") / "run", PAIR, steps=STEPS)


def fresh(good: Path, at: Path) -> Path:
    shutil.copytree(good, at / "run", symlinks=True)
    return at / "run"


def answers(replay: Replay) -> dict[int, tuple[int, object]]:
    """Every window's status and its JSON, strictly parsed; the scene's too (as -1)."""
    client = TestClient(replay_app(replay, TOKEN), headers={"Authorization": f"Bearer {TOKEN}"})
    base = f"/v1/experiments/{EXP}/view"
    r = client.get(f"{base}/scene")
    out = {-1: (r.status_code, strict_json(r.content))}
    for w in range(replay.windows):
        r = client.get(f"{base}/frames", params={"window": w})
        out[w] = (r.status_code, strict_json(r.content))
    return out


@pytest.mark.parametrize(("name", "breaking", "expect"), CASES, ids=[c[0] for c in CASES])
def test_a_broken_folder_gets_a_clear_answer_naming_the_file(good, tmp_path, name, breaking,
                                                             expect):
    folder = fresh(good, tmp_path)
    line = breaking(folder)
    started = time.monotonic()
    if isinstance(expect, AtStart):
        with pytest.raises(ResultsError) as caught:
            Replay(folder, window=WINDOW)
        assert time.monotonic() - started < LIMIT_S
        if expect.line is not True and expect.line is not False:
            line = expect.line
        where = f"{folder}/{expect.file}" + (f":{line}" if expect.line else "")
        assert str(caught.value).startswith(where + ": "), (str(caught.value), where)
        assert expect.says in str(caught.value), str(caught.value)
        return
    replay = Replay(folder, window=WINDOW)
    got = answers(replay)
    assert time.monotonic() - started < LIMIT_S
    bad = {w: body for w, (status, body) in got.items() if status != 200}
    assert all(status in (200, 500) for status, _ in got.values()), got
    for w, (status, body) in got.items():
        if status == 200 and w >= 0:
            assert body["start"] == w * WINDOW and body["frames"][0]["f"] == "full"
    if isinstance(expect, Accepted):
        assert bad == {}, bad
        assert expect.steps is None or replay.steps == expect.steps
        return
    own = (expect.step + 1) // WINDOW
    assert own in bad and set(bad) <= {own, own + 1}, sorted(bad)
    for answer in bad.values():
        assert answer == {"detail": answer["detail"], "file": f"{folder}/{expect.file}",
                          "line": line}, answer
        assert answer["detail"].startswith(f"{folder}/{expect.file}:{line}: ")
        assert expect.says in answer["detail"], answer


def test_the_corpus_spans_the_classes():
    """At least the 28 kinds of breakage the view was tried with, each answered one way."""
    kinds = {type(e) for _, _, e in CASES}
    assert len(CASES) >= 60 and kinds == {AtStart, InWindow, Accepted}


def test_nothing_outside_the_folder_is_opened(good, tmp_path, monkeypatch):
    """run.json names paths outside, a robot's id climbs out, a log is a link out: every file
    the replay opens, start-up and windows, is one of the folder's own."""
    opened: list[str] = []
    real_open = os.open

    def watched(path, flags, *args, **kwargs):  # os.open's own signature
        opened.append(os.path.realpath(path))
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(os, "open", watched)
    folder = fresh(good, tmp_path)
    edit_json("run.json", lambda d: d.update(scenario_file="/etc/passwd",
                                             definition_file="../../x.rune"))(folder)
    replay = Replay(folder, window=WINDOW)
    for w in range(replay.windows):
        replay.window_json(w)
    inside = os.path.realpath(folder) + "/"
    assert len(set(opened)) >= 4 and all(p.startswith(inside) for p in opened), opened
    for i, breaking in enumerate((to_link(RB01, "/etc/passwd"),
                                  robot0(lambda r: r.update(id="../../etc")),
                                  to_link(f"{LOGS}/map_manager", "/var/log"))):
        folder = fresh(good, tmp_path / str(i))
        breaking(folder)
        opened.clear()
        with pytest.raises(ResultsError):
            Replay(folder)
        inside = os.path.realpath(folder) + "/"
        assert all(p.startswith(inside) for p in opened), opened


def test_rune_view_says_what_is_wrong_and_exits_1(good, tmp_path):
    """The command itself: ``rune view: FILE: what`` on stderr, status 1, no traceback."""
    rune = Path(sys.executable).parent / "rune"
    broken = {"list": write("run.json", "[1]"), "nan": replace(MASTER, 11, fields(t=NAN)),
              "link": to_link(RB01, "/etc/passwd"), "fifo": to_fifo(MASTER)}
    runs = {}
    for name, breaking in broken.items():
        (tmp_path / name).mkdir()
        folder = fresh(good, tmp_path / name)
        breaking(folder)
        runs[name] = (folder, subprocess.Popen(
            [str(rune), "view", str(folder), "--port", "1"], stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, env={**os.environ, "RUNE_TOKEN": TOKEN}))
    for name, (folder, proc) in runs.items():
        _, err = proc.communicate(timeout=120)
        text = err.decode()
        assert proc.returncode == 1, (name, text)
        assert "Traceback" not in text and text.startswith(f"rune view: {folder}/"), text
