"""Scenario 3 for real, opened as Foxglove opens it: the MCAP file the run writes at its end
(``rune run --mcap``) and the live server it serves while it steps (``--foxglove``), with two
clients of Foxglove's WebSocket protocol connected during the run, one of which goes away
half-way; and a run that failed at step 5, exported as far as it went.

Real containers, the real master, shaper and spaces, in fast mode.
"""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
import websockets
from foxglove_support import FoxgloveClient, read_mcap

from rune_master.run_command import run_scenario
from rune_master.view.foxglove import messages as fm
from rune_master.view.foxglove.export import MCAP_FILE

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow]

STEP_S = 0.25  # scenario 3's step_ms


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


async def _connect(port: int, timeout_s: float = 120.0) -> FoxgloveClient:
    """The server starts with the run, before bring-up: try until it is there."""
    async with asyncio.timeout(timeout_s):
        while True:
            try:
                return await FoxgloveClient.connect(port)
            except (OSError, websockets.InvalidHandshake):
                await asyncio.sleep(0.1)


async def _watch(port: int, leave_after: int | None) -> FoxgloveClient:
    client = await _connect(port)
    await client.advertised({"/scene", "/timing"})
    await client.subscribe("/scene", "/timing")
    if leave_after is None:
        await client.pump(600.0)  # until the server goes with the run
    else:
        await client.until("/scene", leave_after, 120.0)
        client.ws.transport.abort()  # gone, without a close handshake
    return client


@pytest.fixture(scope="module")
def scenario3_run(repo_root, tmp_path_factory, docker_client, robot_image):
    """Scenario 3 in fast mode with --mcap and --foxglove PORT, two live clients watching."""
    import os

    if os.geteuid() != 0:
        pytest.fail("needs root (network namespaces, tc)")
    results = tmp_path_factory.mktemp("foxglove-results")
    port = _free_port()
    cwd = os.getcwd()
    os.chdir(repo_root)  # compose/generated and the scenario paths are repo-relative

    async def main():
        run = asyncio.create_task(run_scenario(Path("scenarios/scenario3"), "fast", None,
                                               results, port=0, mcap=True,
                                               foxglove_port=port))
        watchers = [asyncio.create_task(_watch(port, None)),
                    asyncio.create_task(_watch(port, 40))]
        code = await run
        return code, await asyncio.gather(*watchers)

    try:
        code, (stayed, left) = asyncio.run(main())
    finally:
        os.chdir(cwd)
    (folder,) = results.glob("scenario3-*")
    return code, folder, stayed, left


def test_the_run_writes_its_mcap_and_it_reads_back_as_the_logs_say(scenario3_run) -> None:
    code, folder, _, _ = scenario3_run
    run = json.loads((folder / "run.json").read_text())
    assert code == 0 and run["state"] == "stopped", run["why"]
    assert "mcap_error" not in run
    rec = read_mcap(folder / MCAP_FILE)
    logs = folder / "logs" / run["experiment"]
    steps = [e for e in _jsonl(logs / "master.jsonl") if e["event"] == "step"]
    scenes = rec.topic("/scene")
    assert len(scenes) == len(steps) > 300  # one SceneUpdate per step
    assert [t for t, _ in scenes] == [fm.ns(s["t"]) for s in steps]
    times = [t for _, _, t, _ in rec.messages]
    assert times == sorted(times)  # time never goes back
    # every robot where its log (its GPS: the Map Manager's ground truth at t_k) says
    for r in (f"rb{i:02d}" for i in range(1, 11)):
        logged = {e["step"]: e["position"] for e in _jsonl(logs / r / f"{r}.jsonl")
                  if e["event"] == "step"}
        last = None
        for s, (_, scene) in zip(steps, scenes, strict=True):
            last = logged.get(s["step"], last)
            (e,) = [e for e in scene["entities"] if e["id"] == f"robot/{r}"]
            p = e["cylinders"][0]["pose"]["position"]
            assert [p["x"], p["y"]] == last, (r, s["step"])
    # every schema is Foxglove's own (or ours), every message valid against it
    assert {n for n in rec.schemas if not n.startswith("rune.")} == {
        "foxglove.SceneUpdate", "foxglove.Log", "foxglove.PosesInFrame"}
    validators = {n: jsonschema.Draft202012Validator(s) for n, s in rec.schemas.items()}
    for _, name, _, msg in rec.messages:
        validators[name].validate(msg)
    # the plans the master recorded: every robot's first, made at step 0, comes with the Map
    # Manager's report at barrier 1 (when the master learns it)
    plans = _jsonl(folder / "plans.jsonl")
    assert plans[0]["step"] == 1
    assert set(plans[0]["plans"]) == {f"rb{i:02d}" for i in range(1, 11)}
    t, first = rec.topic("/plans/rb01")[0]
    assert t == fm.ns(STEP_S) and first["poses"][0]["position"]["x"] == 0.0  # from its source
    assert sum(len(p["plans"]) for p in plans) == sum(
        len(rec.topic(f"/plans/rb{i:02d}")) for i in range(1, 11))
    # the Map Manager's arrivals among the log lines, and the run's facts
    arrivals = [m for _, m in rec.topic("/log")
                if m["name"] == "map_manager" and m["message"].startswith("arrival")]
    assert len(arrivals) == 10
    assert rec.metadata["run"]["scenario"] == "scenario3"
    assert rec.metadata["run"]["version.rune-testbed"] == run["versions"]["rune-testbed"]


def test_a_live_client_gets_a_scene_every_step_and_one_that_leaves_disturbs_nothing(
        scenario3_run) -> None:
    code, folder, stayed, left = scenario3_run
    assert code == 0
    run = json.loads((folder / "run.json").read_text())
    steps = [e for e in _jsonl(folder / "logs" / run["experiment"] / "master.jsonl")
             if e["event"] == "step"]
    got = [round(t / 1e9 / STEP_S) for t, _ in stayed.received["/scene"]]
    assert got, "no SceneUpdate reached the client"
    first = got[0]
    assert first < 10  # it subscribed before stepping began (or in the first steps)
    assert got == list(range(first, steps[-1]["step"] + 1))  # every step from then on
    for _, msg in stayed.received["/scene"][:3]:
        jsonschema.Draft202012Validator(fm.schema("foxglove.SceneUpdate")).validate(msg)
    timing = [m["step"] for _, m in stayed.received["/timing"]]
    assert timing == list(range(timing[0], steps[-1]["step"] + 1))
    assert len(left.received["/scene"]) >= 40
    # the one that went away did not disturb the run: it stepped to its end, every robot in
    assert run["state"] == "stopped" and run["why"] == "every robot arrived"
    assert [s["step"] for s in steps] == list(range(len(steps)))
    master = _jsonl(folder / "logs" / run["experiment"] / "master.jsonl")
    assert not [e for e in master if e["event"] == "error"], "an error event in the run"


def test_a_run_that_failed_at_step_5_exports_what_exists_with_a_warning(
        repo_root, tmp_path, monkeypatch, docker_client, robot_image, root_user) -> None:
    scenario = tmp_path / "scenario3-mm-killed"
    scenario.mkdir()
    text = (repo_root / "scenarios/scenario3/scenario.yaml").read_text()
    (scenario / "scenario.yaml").write_text(text + "faults:\n  - {at_s: 1.25, kill: map_manager}\n")
    (scenario / "experiment.rune").write_text(
        (repo_root / "scenarios/scenario3/experiment.rune").read_text())
    monkeypatch.chdir(repo_root)
    code = asyncio.run(run_scenario(scenario, "fast", None, tmp_path / "results", port=0))
    (folder,) = (tmp_path / "results").glob("scenario3-*")
    run = json.loads((folder / "run.json").read_text())
    assert code == 1 and run["state"] == "failed", run
    assert "the Map Manager failed" in run["why"]
    out = tmp_path / "failed.mcap"
    done = subprocess.run([sys.executable, "-m", "rune_master.cli", "export", str(folder),
                           "--mcap", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "rune export: warning:" in done.stderr and "the run failed" in done.stderr
    steps = [e for e in _jsonl(folder / "logs" / run["experiment"] / "master.jsonl")
             if e["event"] == "step"]
    assert 0 < len(steps) <= 6
    rec = read_mcap(out)
    assert len(rec.topic("/scene")) == len(steps)
    faults = [m["message"] for _, m in rec.topic("/faults")]
    assert any(m.startswith("fault 1 applied") for m in faults), faults
