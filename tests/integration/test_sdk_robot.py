"""Robots that are not the project's, in real experiments (docs/spaces.md, docs/sdk.md).

Real containers, master, shaper and Map Manager, fast mode, as ``rune run`` runs them:

* the SDK's example robot (``straight-robot``, an image of the SDK's wheel alone) and the C
  robot (``c-robot``, a static binary alone) as rb02 of scenario 2's layout: it drives
  straight, tells rb01 its plan, rb01 (the project's robot, lower priority) goes round it, both
  arrive, nothing collides;
* a robot that speaks protocol version 2 as rb02: refused at once with both versions named, in
  its own log, the master's log and ``run.json``; the run goes on without it and rb01 arrives.
  (Barrier 0's timeout is shortened to 23 s: the Map Manager waits half of it for the hello
  that never comes.)
"""

from __future__ import annotations

import asyncio
import io
import json
import tarfile
from pathlib import Path

import docker
import pytest

from rune_master.control.inputs import InputFolders
from rune_master.control.server import image_tag
from rune_master.control.testbed import Testbed
from rune_master.defaults import Timeouts
from rune_master.run_command import run_scenario
from rune_master.site.containers import DockerRuntime
from rune_master.site.labels import PROJECT, PROJECT_KEY

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow]

EXAMPLE = "examples/straight-robot"


def _run(folder: Path, results: Path, monkeypatch, repo_root: Path,
         timeouts: Timeouts | None = None) -> tuple[int, Path]:
    monkeypatch.chdir(repo_root)  # compose/generated is repo-relative
    testbed = None if timeouts is None else Testbed(
        DockerRuntime(docker.from_env()), image_tag(), results,
        inputs=InputFolders.of([folder]), timeouts=timeouts)
    code = asyncio.run(run_scenario(folder, "fast", None, results, port=0, testbed=testbed))
    (out,) = results.glob("*-*")
    return code, out


def _log(out: Path, name: str) -> list[dict]:
    """A log of the run's folder (``logs/<experiment>/…``), one object a line."""
    (path,) = out.glob(f"logs/*/{name}")
    return [json.loads(line) for line in path.read_text().splitlines()]


def _image(docker_client, ref: str) -> None:
    import docker.errors

    try:
        docker_client.images.get(ref)
    except docker.errors.ImageNotFound:
        pytest.fail(f"image {ref} is missing: run `make images`")


@pytest.mark.parametrize(("example", "last_words"), [("straight-robot", "finalized"),
                                                    ("c-robot", "stopped")])
def test_an_example_robot_runs_scenario2s_layout_to_its_goals(
        example, last_words, repo_root, tmp_path, monkeypatch, docker_client, robot_image,
        image_tag, root_user) -> None:
    """The SDK's example and the C robot (examples/c-robot: a static binary alone in its
    image), each rb02 of scenario 2's layout."""
    _image(docker_client, f"{example}:{image_tag}")
    code, out = _run(repo_root / "examples" / example, tmp_path, monkeypatch, repo_root)
    summary = json.loads((out / "summary.json").read_text())
    assert code == 0, summary["why"]
    assert summary["why"] == "every robot arrived" and summary["collisions"] == 0
    robots = {r["id"]: r for r in summary["robots"]}
    assert robots["rb01"]["arrived"] and robots["rb02"]["arrived"]
    assert robots["rb01"]["replans"] >= 1  # it gave way to the example robot
    assert robots["rb02"]["path_m"] == pytest.approx(robots["rb02"]["straight_m"], abs=0.5)
    # the example robot's own log: its settings, its steps, and its last words
    lines = _log(out, "rb02/rb02.jsonl")
    assert {"settings", "step", "stopped", last_words} <= {line["event"] for line in lines}
    assert any(line["event"] == "step" and line["state"] == "arrived" for line in lines)


# A robot image that speaks version 2: the project's robot with its stated version changed.
SPEAKS_2 = '''
import runpy
import runespace.barrier_client, runespace.network
runespace.barrier_client.PROTOCOL_VERSION = 2
runespace.network.PROTOCOL_VERSION = 2
runpy.run_module("robot", run_name="__main__", alter_sys=True)
'''


@pytest.fixture()
def robot_of_version_2(docker_client, robot_image, image_tag):
    ref = f"rune-test-v2-robot:{image_tag}"
    context = io.BytesIO()
    dockerfile = (f"FROM {robot_image}\nCOPY speaks2.py /opt/speaks2.py\n"
                  'ENTRYPOINT ["/opt/rune/bin/python", "/opt/speaks2.py"]\n').encode()
    with tarfile.open(fileobj=context, mode="w") as tar:
        for name, data in (("Dockerfile", dockerfile), ("speaks2.py", SPEAKS_2.encode())):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    context.seek(0)
    docker_client.images.build(fileobj=context, custom_context=True, tag=ref, rm=True,
                               network_mode="none", labels={PROJECT_KEY: PROJECT})
    yield ref
    docker_client.images.remove(ref, force=True)


def test_a_robot_of_another_protocol_version_is_out_at_once_and_the_run_goes_on(
        repo_root, tmp_path, monkeypatch, docker_client, robot_of_version_2,
        root_user) -> None:
    folder = tmp_path / "v2"
    folder.mkdir()
    # rb02 away from rb01's goal: refused, it stays in the world where it stands, as a robot
    # out of the run does, and in scenario 2 it stands on rb01's destination
    scenario = (repo_root / EXAMPLE / "scenario.yaml").read_text()
    two = "source: [20.0, -20.0], destination: [-20.0, 20.0]"
    assert two in scenario
    (folder / "scenario.yaml").write_text(scenario.replace(
        two, "source: [20.0, 20.0], destination: [-20.0, -20.0]"))
    rune = (repo_root / EXAMPLE / "experiment.rune").read_text()
    image = robot_of_version_2.split(":")[0]
    (folder / "experiment.rune").write_text(
        rune.replace("straight-robot)", f"{image})"))
    # barrier 0 in 20 s (+ 1 s a space), not 2 minutes: the Map Manager waits half of it for
    # the hello that never comes
    code, out = _run(folder, tmp_path / "results", monkeypatch, repo_root,
                     Timeouts(first_barrier_s=20.0))
    run = json.loads((out / "run.json").read_text())
    why = "speaks space protocol 2; the master speaks 1 (header Rune-Protocol)"
    assert code == 0, run["why"]
    assert run["why"] == "every live robot arrived (1 out of the run)"
    assert run["spaces_failed"] == {"rb02": why}  # the results
    master = _log(out, "master.jsonl")
    failed = [e for e in master if e["event"] == "space_failed"]
    assert [(e["space"], e["why"], e["step"]) for e in failed] == [("rb02", why, 0)]
    own = _log(out, "rb02/rb02.jsonl")
    (mismatch,) = [line for line in own if line["event"] == "protocol_mismatch"]
    assert (mismatch["space_protocol"], mismatch["master_protocol"]) == (2, 1)
    assert "the space speaks space protocol 2, the master 1" in mismatch["why"]
    assert [e for e in own if e["event"] == "step"] == []  # it never took part
    summary = json.loads((out / "summary.json").read_text())
    assert summary["spaces_failed"] == {"rb02": why}
    robots = {r["id"]: r for r in summary["robots"]}
    assert robots["rb01"]["arrived"]
