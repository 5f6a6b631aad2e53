"""A run never dies silently: every failure ends it the same way, with real containers.

A failure anywhere (the shaper at a step, the container engine half-way through bring-up, the
nfqueue backend's scheduler process killed) must leave the run ``failed`` with a one-line reason
that names what failed, ``rune run`` exiting 1, ``run.json`` written, and nothing labelled
left on the engine. Link overrides set over REST while the shaper works on its own thread must
not race it: the shaper works on the step's snapshot, and the last override wins.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import threading
import time
from pathlib import Path

import httpx
import pytest
from leftovers import assert_nothing_left
from rune_text import rune_definition
from waiting import wait_for

from channel.deltaq import DeltaQ
from channel.shaper import BACKENDS, ShaperError, quantise
from rune_master.control.inputs import InputFolders
from rune_master.control.testbed import Testbed
from rune_master.run_command import run_scenario
from rune_master.site.containers import DockerRuntime
from rune_master.site.resources import SpaceSpec

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow,
              pytest.mark.usefixtures("robot_image", "root_user")]


class ShaperFailingAt:
    """A real backend that raises at one step's apply, as a dying backend would."""

    def __init__(self, name: str, step: int) -> None:
        self.inner = BACKENDS.create(name)
        self.name = self.inner.name
        self.fail_at = step
        self.calls = 0

    def apply_matrix(self, *args, **kwargs) -> int:
        if self.calls == self.fail_at:
            raise ShaperError(f"injected failure at step {self.calls}")
        self.calls += 1
        return self.inner.apply_matrix(*args, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self.inner, name)


class RuntimeFailingAt(DockerRuntime):
    """The Docker runtime, refusing the n-th space it is asked to start."""

    def __init__(self, client, nth: int) -> None:
        super().__init__(client)
        self.nth, self.started = nth, 0

    def run_space(self, spec: SpaceSpec) -> str:
        self.started += 1
        if self.started == self.nth:
            raise RuntimeError(f"injected: the engine refused space {spec.space}")
        return super().run_space(spec)


def _rune_run(folder: Path, results: Path, testbed: Testbed) -> int:
    return asyncio.run(run_scenario(folder, "fast", None, results, port=0, testbed=testbed))


def _run_json(results: Path) -> dict:
    (run_json,) = results.glob("*/run.json")
    return json.loads(run_json.read_text())


def test_a_shaper_failing_at_step_5_fails_the_run_and_leaves_nothing(
        repo_root, tmp_path, docker_client, image_tag, capsys):
    testbed = Testbed(DockerRuntime(docker_client), image_tag, tmp_path, tmp_path / "compose",
                      shaper_factory=lambda name: ShaperFailingAt(name, 5),
                      inputs=InputFolders.of([repo_root / "scenarios"]))
    code = _rune_run(repo_root / "scenarios/scenario2", tmp_path, testbed)
    meta = _run_json(tmp_path)
    assert code == 1
    assert meta["state"] == "failed"
    assert meta["why"].startswith("step 5: ShaperError: injected failure"), meta["why"]
    assert f"failed: {meta['why']}" in capsys.readouterr().err.replace("\n", " ")
    logs = next(tmp_path.glob("*/run.json")).parent / "logs" / meta["experiment"]
    errors = [json.loads(x) for x in (logs / "master.jsonl").read_text().splitlines()
              if '"event": "error"' in x]
    assert errors and "Traceback" in errors[0]["traceback"]
    assert (logs / "rb01").is_dir(), "the spaces' logs are collected"
    assert_nothing_left(docker_client, meta["experiment"])


def test_a_runtime_failing_at_the_3rd_of_10_spaces_fails_bringup_and_leaves_nothing(
        tmp_path, docker_client, image_tag, capsys):
    folder = tmp_path / "ten"
    folder.mkdir()
    robots = "\n".join(f"  - {{id: rb{i:02d}, priority: {i}, source: [{3 * i}.0, 0.0], "
                       f"destination: [{3 * i}.0, 30.0]}}" for i in range(1, 10))
    (folder / "scenario.yaml").write_text(f"name: ten\nenvironment: {{preset: indoor}}\n"
                                          f"time_limit_s: 60\nrobots:\n{robots}\n")
    (folder / "experiment.rune").write_text(rune_definition({"rb[01-09]": "local"}))
    results = tmp_path / "results"
    testbed = Testbed(RuntimeFailingAt(docker_client, 3), image_tag, results,
                      tmp_path / "compose", inputs=InputFolders.of([folder]))
    code = _rune_run(folder, results, testbed)
    meta = _run_json(results)
    assert code == 1 and meta["state"] == "failed"
    assert meta["why"] == "bring-up: RuntimeError: injected: the engine refused space rb02"
    assert f"failed: {meta['why']}" in capsys.readouterr().err.replace("\n", " ")
    assert meta["leftovers"] == []
    assert_nothing_left(docker_client, meta["experiment"])


def test_the_nfqueue_scheduler_killed_mid_run_fails_the_run_naming_it(master, repo_root,
                                                                        docker_client):
    client, testbed, _ = master
    body = {"scenario": str(repo_root / "scenarios/scenario2/scenario.yaml"),
            "definition": str(repo_root / "scenarios/scenario2/experiment.rune"),
            "mode": "realtime", "shaper": "nfqueue"}
    exp = client.post("/v1/experiments", json=body).json()["id"]
    client.post(f"/v1/experiments/{exp}/start")
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= 3, 120, "steps")
    run = testbed.get(exp)
    scheduler = run.site.shaper._scheduler.process  # the backend's own user-space process
    killed_at = time.monotonic()
    os.kill(scheduler.pid, signal.SIGKILL)
    status = wait_for(lambda: (s := client.get(f"/v1/experiments/{exp}").json())["state"]
                      == "failed" and s, run.settings.timeouts.barrier_s + 60, "the run to fail")
    assert time.monotonic() - killed_at <= run.settings.timeouts.barrier_s
    assert "ShaperError" in status["why"] and "scheduler" in status["why"], status["why"]
    assert f"pid {scheduler.pid}" in status["why"] and "killed by signal 9" in status["why"]
    meta = json.loads((Path(status["results"]) / "run.json").read_text())
    assert meta["state"] == "failed" and meta["why"] == status["why"]
    assert_nothing_left(docker_client, exp)


LONG_RUN = """
name: long
environment: {preset: indoor}
mode: fast
time_limit_s: 3000
robots:  # side by side, 8 m apart, for a kilometre: connected, and far from arriving
  - {id: rb01, priority: 1, source: [0.0, 0.0], destination: [0.0, 1000.0]}
  - {id: rb02, priority: 2, source: [8.0, 0.0], destination: [8.0, 1000.0]}
"""
PAIR = rune_definition({"rb[01-02]": "local"})


def test_overrides_put_and_deleted_while_a_fast_run_steps_never_race_the_shaper(master):
    client, testbed, _ = master
    body = {"scenario_text": LONG_RUN, "definition_text": PAIR}
    exp = client.post("/v1/experiments", json=body).json()["id"]
    client.post(f"/v1/experiments/{exp}/start")
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= 2, 120, "steps")
    statuses: list[int] = []
    stop = threading.Event()

    def hammer(src: str, dst: str) -> None:
        with httpx.Client(base_url=client.base_url, headers=client.headers, timeout=30) as c:
            i = 0
            while not stop.is_set():
                i += 1
                q = {"loss": (i % 50) / 100, "delay_ms": i % 40, "bandwidth_bps": 1e6 + i}
                statuses.append(c.put(f"/v1/experiments/{exp}/links/{src}/{dst}",
                                      json=q).status_code)
                statuses.append(c.delete(f"/v1/experiments/{exp}/links/{src}/{dst}")
                                .status_code)

    threads = [threading.Thread(target=hammer, args=pair)
               for pair in (("rb01", "rb02"), ("rb02", "rb01"), ("rb01", "rb02"))]
    before = client.get(f"/v1/experiments/{exp}").json()["step"]
    for t in threads:
        t.start()
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= before + 50, 60,
             "steps while overrides change")
    stop.set()
    for t in threads:
        t.join(30)
    assert statuses and set(statuses) <= {200, 204, 404}, sorted(set(statuses))
    last = {"loss": 0.25, "delay_ms": 33.3, "jitter_ms": 1.2, "bandwidth_bps": 3e6}
    assert client.put(f"/v1/experiments/{exp}/links/rb01/rb02", json=last).status_code == 200
    step = client.get(f"/v1/experiments/{exp}").json()["step"]
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= step + 3, 60,
             "steps after the last override")
    client.post(f"/v1/experiments/{exp}/pause")
    status = client.get(f"/v1/experiments/{exp}").json()
    assert status["state"] == "paused", status
    links = {(x["src"], x["dst"]): x for x in client.get(f"/v1/experiments/{exp}/links").json()}
    assert links[("rb01", "rb02")]["overridden"] and links[("rb01", "rb02")]["quality"] == last
    applied = testbed.get(exp).site.shaper.applied("rb01")["rb02"]
    assert applied == quantise(DeltaQ(0.25, 33.3, 1.2, 3e6)), "the last override wins"
    client.post(f"/v1/experiments/{exp}/stop")
    final = wait_for(lambda: (s := client.get(f"/v1/experiments/{exp}").json())["state"]
                     in ("stopped", "failed") and s, 60, "the run to stop")
    assert final["state"] == "stopped", final["why"]
