"""``rune check-space IMAGE``: a robot image against the space protocol, in a real experiment.

The image runs as rb02 of a small experiment (:data:`SCENARIO`: scenario 2's field and robots,
rb02 crossing rb01's path at the centre instead of meeting it head-on, so that a candidate which
is put out of the run, and stays where it stands, blocks nobody's goal) beside the Map Manager and
the project's robot as rb01, the reference, whose lower priority makes it give way. Fast mode;
barrier 0's timeout is :data:`FIRST_BARRIER_S` plus a second a space, not minutes, so that a
candidate that never connects is found out in half a minute.

Then the results folder alone is read (:func:`findings`, which tests call on folders of their
own) for what the candidate did wrong, step by step, each problem one line ``step K: kind: what``:

* ``wrong version``: the master refused it (it stated another protocol version, or none);
* ``late``: it missed a barrier (the master's timeout);
* ``malformed``: an arrival the master could not read, a line the Map Manager could not, or a
  report in another's name (what it sent and what was expected, from the Map Manager);
* ``never reported``: no report to the Map Manager for several steps in a row, or never a hello;
* ``crashed``, ``closed``: its own log's crash, or its barrier channel closed under the run;
* ``did not arrive``: not at its destination by the time limit; ``collided``: the Map Manager
  saw it touch something; and the reference robot's own failure to arrive.

Exit status 0 when there is none, 1 otherwise (also when the run itself failed).
"""

from __future__ import annotations

import asyncio
import json
import re
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import docker

from rune_master.control.inputs import InputFolders
from rune_master.control.server import image_tag
from rune_master.control.testbed import Testbed
from rune_master.defaults import Timeouts
from rune_master.definitions.modules import ModuleBinding
from rune_master.run_command import run_scenario
from rune_master.site.containers import DockerRuntime

CANDIDATE = "rb02"
REFERENCE = "rb01"
MODULES = "candidate.so.*"  # the candidate's module pattern in DEFINITION
#: barrier 0's timeout in a check (plus a second a space); the Map Manager waits half of it
#: for the robots' hellos
FIRST_BARRIER_S = 30.0

SCENARIO = """\
# rune check-space: the candidate image is rb02 (experiment.rune); rb01 is the project's robot.
name: check-space
description: a robot image against the space protocol (rune check-space)
environment:
  preset: indoor
robot_defaults:
  radius: 1.0
  max_velocity: 0.5
sensors:
  visual_range: 10.0
step_ms: 250
time_limit_s: 300
mode: fast
on_arrival: leave
robots:
  - {id: rb01, priority: 1, source: [-20.0, 20.0], destination: [20.0, -20.0]}
  - {id: rb02, priority: 2, source: [20.0, 20.0], destination: [-20.0, -20.0]}
"""

DEFINITION = """\
# rune check-space: the candidate image as rb02, beside the Map Manager and the reference rb01.
BGNMODULELIST
MODULE({modules}, robot, {image})
ENDMODULELIST
BGNSPACELIST
SPACE(map_manager, local, map_manager.so.1)
SPACE(rb01, local, robot.so.1)
SPACE(rb02, local, candidate.so.1)
ENDSPACELIST
BGNCONDUITLIST
CONDUIT(rb*, map_manager)
CONDUIT(map_manager, rb*)
CONDUIT(rb*, rb*)
ENDCONDUITLIST
"""


@dataclass(frozen=True, order=True)
class Finding:
    step: int | None  # None: not tied to one step (the end of the run)
    kind: str
    what: str

    def line(self) -> str:
        return f"{'end' if self.step is None else f'step {self.step}'}: {self.kind}: {self.what}"


@dataclass
class Verdict:
    findings: list[Finding] = field(default_factory=list)
    passed_line: str = ""

    @property
    def passed(self) -> bool:
        return not self.findings


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            value = json.loads(line)
        except json.JSONDecodeError:
            continue  # a torn last line
        if isinstance(value, dict):
            out.append(value)
    return out


def _log(folder: Path, name: str) -> list[dict]:
    """``logs/<experiment>/<name>`` of a results folder (every log is one level down)."""
    return next((_jsonl(p) for p in sorted(folder.glob(f"logs/*/{name}"))), [])


def _kind_of(why: str) -> str:
    """What a reason for being out of the run says the candidate did wrong."""
    for words, kind in (("speaks space protocol", "wrong version"),
                        ("said hello in space protocol", "wrong version"),
                        ("missed barrier", "late"), ("malformed", "malformed"),
                        ("sent ", "malformed"), ("no report", "never reported"),
                        ("connection closed", "closed"), ("killed", "killed")):
        if words in why:
            return kind
    return "out of the run"


def findings(folder: Path, candidate: str = CANDIDATE, reference: str = REFERENCE) -> Verdict:
    """What ``candidate`` did wrong in the run whose results are ``folder``."""
    run = json.loads((folder / "run.json").read_text())
    master = _log(folder, "master.jsonl")
    mm = _log(folder, "map_manager/map_manager.jsonl")
    own = _log(folder, f"{candidate}/{candidate}.jsonl")
    found: list[Finding] = []
    if run.get("state") != "stopped":
        found.append(Finding(None, "run failed", str(run.get("why"))))
    failed = [e for e in master if e.get("event") == "space_failed"
              and e.get("space") == candidate]
    why_out = (run.get("spaces_failed") or {}).get(candidate)
    for e in failed:
        found.append(_at_step(e.get("step"), str(e.get("why"))))
    if why_out and not failed:
        found.append(Finding(None, _kind_of(why_out), why_out))
    refused = bool(why_out) and _kind_of(why_out) == "wrong version"
    initialised = next((e for e in mm if e.get("event") == "initialised"), {})
    if candidate in (initialised.get("missing") or []) and not refused:
        found.append(Finding(0, "never reported", "it never said hello to the Map Manager "
                             "(TCP 7100 on the management network, docs/spaces.md)"))
    for e in own:
        if e.get("event") == "crashed":
            found.append(Finding(_step_of(e.get("where")), "crashed",
                                 f"{e.get('error')} (in {e.get('where')})"))
    for e in mm:
        if e.get("event") == "collision" and candidate in (e.get("a"), e.get("b")):
            other = e["b"] if e.get("a") == candidate else e.get("a")
            found.append(Finding(e.get("step"), "collided", f"with {other} at distance "
                                 f"{e.get('distance')} m"))
    summary = _summary(folder)
    robots = {r.get("id"): r for r in summary.get("robots", [])}
    me, ref = robots.get(candidate, {}), robots.get(reference, {})
    if not why_out and not me.get("arrived"):
        found.append(Finding(None, "did not arrive", "not at its destination within the time "
                             "limit (the Map Manager's ground truth)"))
    if not ref.get("arrived"):
        found.append(Finding(None, "reference did not arrive", f"{reference}, the project's "
                             "robot, did not reach its destination"))
    verdict = Verdict(sorted(found, key=lambda f: (f.step is None, f.step or 0, f.kind)))
    if verdict.passed:
        verdict.passed_line = (
            f"{candidate} arrived in {me.get('time_to_goal_s')} s (ideal {me.get('ideal_s')} s), "
            f"{reference} in {ref.get('time_to_goal_s')} s; 0 collisions, "
            f"{summary.get('steps')} steps")
    return verdict


def _at_step(step: int | None, why: str) -> Finding:
    """A reason that names its own step (the Map Manager's: ``step 3: sent …``, found at the
    next barrier) is a finding at that step."""
    said = re.match(r"step (\d+): (.*)", why, re.DOTALL)
    if said:
        step, why = int(said[1]), said[2]
    return Finding(step, _kind_of(why), why)


def _summary(folder: Path) -> dict:
    try:
        return json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return {}


def _step_of(where: object) -> int | None:
    parts = str(where).split()
    return int(parts[1]) if len(parts) == 2 and parts[0] == "step" and parts[1].isdigit() \
        else None


def image_problem(image: str) -> str | None:
    """Why ``image`` cannot be a module's image (None: it can)."""
    try:
        ModuleBinding(MODULES, "robot", image)
    except ValueError as e:
        return str(e)
    return None


def experiment_folder(image: str, into: Path) -> Path:
    """The check's two input files for ``image``."""
    into.mkdir(parents=True, exist_ok=True)
    (into / "scenario.yaml").write_text(SCENARIO)
    (into / "experiment.rune").write_text(DEFINITION.format(modules=MODULES, image=image))
    return into


async def run_check(image: str, results: Path, timeouts: Timeouts | None = None
                    ) -> tuple[int, Path | None]:
    """Run the check's experiment; (run_scenario's status, the results folder)."""
    timeouts = timeouts or Timeouts(first_barrier_s=FIRST_BARRIER_S)
    with tempfile.TemporaryDirectory(prefix="rune-check-") as tmp:
        folder = experiment_folder(image, Path(tmp) / "check-space")
        testbed = Testbed(DockerRuntime(docker.from_env()), image_tag(), results,
                          inputs=InputFolders.of([folder]), timeouts=timeouts)
        before = set(results.glob("check-space-*"))
        status = await run_scenario(folder, "fast", None, results, port=0, testbed=testbed)
    made = sorted(set(results.glob("check-space-*")) - before)
    return status, (made[-1] if made else None)


def report(image: str, verdict: Verdict, folder: Path) -> Iterable[str]:
    if verdict.passed:
        yield f"check-space {image}: pass: {verdict.passed_line}"
    else:
        n = len(verdict.findings)
        yield f"check-space {image}: FAIL ({n} problem{'s' * (n != 1)})"
        for f in verdict.findings:
            yield f"  {f.line()}"
    yield f"  results: {folder}"


def check_space(image: str, results: Path) -> int:
    """``rune check-space``: 0 when ``image`` speaks the protocol and reaches its goal."""
    import uvloop

    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        _, folder = runner.run(run_check(image, results))
    if folder is None:  # the experiment was never created (e.g. a bad image name)
        print(f"check-space {image}: FAIL: the experiment could not be created")
        return 1
    verdict = findings(folder)
    for line in report(image, verdict, folder):
        print(line)
    return 0 if verdict.passed else 1
