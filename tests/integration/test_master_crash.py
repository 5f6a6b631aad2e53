"""Failure paths with real processes: a space killed mid-run, a master killed with SIGKILL."""

from __future__ import annotations

import time

import master_process as crashed
import pytest
from waiting import wait_for

from rune_master.site.labels import selector

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow]


def scenario_body(repo_root, name: str = "scenario2") -> dict:
    return {"scenario": str(repo_root / f"scenarios/{name}/scenario.yaml"),
            "definition": str(repo_root / f"scenarios/{name}/experiment.rune"),
            "mode": "realtime"}


def test_a_killed_space_is_failed_within_the_timeout_and_the_others_go_on(
        master, repo_root, docker_client):
    client, testbed, _ = master
    exp = client.post("/v1/experiments", json=scenario_body(repo_root)).json()["id"]
    client.post(f"/v1/experiments/{exp}/start")
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= 2, 120, "steps")
    killed_at = time.monotonic()
    docker_client.containers.get(f"rune-{exp}-rb02").kill()
    timeout_s = testbed.get(exp).settings.timeouts.barrier_s

    def rb02_failed():
        spaces = client.get(f"/v1/experiments/{exp}").json()["spaces"]
        return next(s for s in spaces if s["name"] == "rb02")["state"] == "failed"

    wait_for(rb02_failed, timeout_s + 5, "rb02 to be declared failed")
    assert time.monotonic() - killed_at <= timeout_s + 2
    step = client.get(f"/v1/experiments/{exp}").json()["step"]
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= step + 4, 30,
             "steps to go on without rb02")
    status = client.get(f"/v1/experiments/{exp}").json()
    assert status["state"] == "running"
    assert {s["name"] for s in status["spaces"] if s["state"] == "live"} == {"map_manager",
                                                                             "rb01"}


def test_rune_down_cleans_up_after_a_master_killed_with_sigkill(repo_root, docker_client,
                                                                robot_image, root_user,
                                                                tmp_path):
    serving = crashed.rune_serve(repo_root, tmp_path, 18470, "crash-test-token")
    with serving as (client, env, master):
        exp = client.post("/v1/experiments", json=scenario_body(repo_root)).json()["id"]
        client.post(f"/v1/experiments/{exp}/start")
        wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= 2, 120,
                 "steps")
        assert docker_client.containers.list(all=True, filters=selector(exp))
        # this master's own: another run on the machine has a scheduler of its own
        schedulers = crashed.schedulers_of(master.pid)
        shaper = client.get(f"/v1/experiments/{exp}").json()["shaper_backend"]
        assert len(schedulers) == (shaper == "nfqueue"), (shaper, schedulers)
    left = crashed.rune(repo_root, env, "verify")
    assert left.returncode == 1 and f"container rune-{exp}-rb01" in left.stdout, left.stdout
    assert f"network   rune-{exp}-experiment" in left.stdout, left.stdout
    # the scheduler goes with its master: its control socket closed
    crashed.assert_schedulers_exit(schedulers)
    crashed.assert_down_leaves_nothing_of(repo_root, env, docker_client, exp, schedulers)
