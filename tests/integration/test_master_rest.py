"""End to end over real HTTP with real containers: the researcher's control of an experiment.

A master (control API on 127.0.0.1, space endpoint on the experiment's management network)
runs scenario 2's two robots and Map Manager in real containers, stepped through the WebSocket
barrier, shaped by the kernel's backend. The test drives it as a user would, over REST.
"""

from __future__ import annotations

import io
import json
import tarfile
import time

import httpx
import pytest
from waiting import wait_for

from rune_master.site.labels import selector

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow]


def test_create_start_pause_resume_stop_logs_delete(master, repo_root, docker_client):
    client, testbed, tmp_path = master
    body = {"scenario": str(repo_root / "scenarios/scenario2/scenario.yaml"),
            "definition": str(repo_root / "scenarios/scenario2/experiment.rune"),
            "mode": "realtime"}
    created = client.post("/v1/experiments", json=body)
    assert created.status_code == 201, created.text
    exp = created.json()["id"]
    assert client.post(f"/v1/experiments/{exp}/start").status_code == 200

    def status():
        return client.get(f"/v1/experiments/{exp}").json()

    running = wait_for(lambda: status()["step"] >= 4 and status(), 120, "steps to advance")
    assert running["state"] == "running" and running["shaper_backend"] in ("netem", "nfqueue")
    assert {s["name"]: s["state"] for s in running["spaces"]} == {
        "map_manager": "live", "rb01": "live", "rb02": "live"}
    assert (tmp_path / "compose" / exp / "docker-compose.yml").exists()

    links = client.get(f"/v1/experiments/{exp}/links").json()
    assert {(ln["src"], ln["dst"]) for ln in links} == {("rb01", "rb02"), ("rb02", "rb01")}

    assert client.post(f"/v1/experiments/{exp}/pause").json()["state"] == "paused"
    engine = testbed.get(exp).engine
    # the pause has taken hold once the engine holds a gathered step back from its release
    wait_for(lambda: engine.status.held is not None, 30,
             lambda: f"the pause to hold a step: {engine.status}")
    held = engine.status.held
    assert status()["step"] == held - 1, (held, status())
    # and it holds: for 4 steps' worth of real time (the behaviour under test, not a wait)
    # nothing is released, and the same step is still the one held
    time.sleep(4 * 0.25)
    assert (status()["step"], engine.status.held) == (held - 1, held), \
        f"steps advanced while paused: {engine.status}"
    assert client.post(f"/v1/experiments/{exp}/resume").json()["state"] == "running"
    wait_for(lambda: status()["step"] >= held + 3, 30, "steps after resume")

    assert client.post(f"/v1/experiments/{exp}/stop").status_code == 200
    final = wait_for(lambda: status()["state"] == "stopped" and status(), 30, "stop")
    assert "user" in final["why"]

    logs = client.get(f"/v1/experiments/{exp}/logs")
    assert logs.status_code == 200 and logs.headers["content-type"] == "application/gzip"
    with tarfile.open(fileobj=io.BytesIO(logs.content)) as tar:
        master_log = tar.extractfile(f"{exp}/master.jsonl").read().decode().splitlines()
        # every space's log is whole: copied once it had exited, its last words in it
        # (whether the stop found it at the barrier or mid-step)
        last_words = {space: [json.loads(x)["event"] for x in tar.extractfile(
            f"{exp}/{space}/{space}.jsonl").read().decode().splitlines()].count("stopped")
            for space in ("map_manager", "rb01", "rb02")}
    assert any(json.loads(line)["event"] == "finished" for line in master_log)
    assert last_words == {"map_manager": 1, "rb01": 1, "rb02": 1}

    events = client.get(f"/v1/experiments/{exp}/events")
    lines = [json.loads(x[6:]) for x in events.text.splitlines() if x.startswith("data: ")]
    assert any(e["event"] == "step" for e in lines)
    assert lines[-1]["event"] == "finished"

    assert client.delete(f"/v1/experiments/{exp}").status_code == 204
    assert client.get(f"/v1/experiments/{exp}").status_code == 404
    assert docker_client.containers.list(all=True, filters=selector(exp)) == []
    assert docker_client.networks.list(filters=selector(exp)) == []


def test_control_api_needs_the_token_and_names_bad_fields(master):
    client, _, _ = master
    anonymous = httpx.Client(base_url=client.base_url)
    assert anonymous.get("/v1/experiments").status_code == 401
    assert client.get("/v1/experiments/nope").status_code == 404
    bad = client.post("/v1/experiments", json={"scenario": "x.yaml"})
    assert bad.status_code == 422 and "definition" in bad.text
    missing = client.post("/v1/experiments", json={"scenario": "/nonexistent.yaml",
                                                   "definition_text": "BGNSPACELIST"})
    assert missing.status_code == 422 and "/nonexistent.yaml" in missing.text

