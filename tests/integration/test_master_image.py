"""The rune-master image runs the master: REST in, a whole experiment out, from its container.

The master is started from its own image, as a lab would deploy it, not from this checkout:
host network (its control API on 127.0.0.1, the experiment's gateways on the host), the host's
pid namespace (the spaces' namespaces are ``/proc/<pid>/ns/net``), the capabilities to enter
them and shape there (NET_ADMIN, SYS_ADMIN, SYS_PTRACE; the robots never get any) and the
engine's socket: ``MASTER_CONTAINER`` below. (A container's /proc/sys is read-only: the host's
ARP-table thresholds, which a large experiment needs raised, are then the host's to set.) A
scenario runs to the end over REST; its results folder appears in the directory mounted for it.
"""

from __future__ import annotations

import json
import socket
import time

import httpx
import pytest
from leftovers import assert_nothing_left
from waiting import wait_for

from rune_master.site.labels import experiment_labels

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow,
              pytest.mark.usefixtures("robot_image", "root_user")]

TOKEN = "image-test-token"
#: How the master's container runs (the README's `docker run` line says the same).
MASTER_CONTAINER = {"pid_mode": "host", "network_mode": "host",
                    "cap_add": ["NET_ADMIN", "SYS_ADMIN", "SYS_PTRACE"]}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_master_image_serves_rest_and_runs_an_experiment(docker_client, image_tag,
                                                            experiment_id, repo_root, tmp_path):
    port = _free_port()
    results = tmp_path / "results"
    results.mkdir()
    master = docker_client.containers.run(
        f"rune-master:{image_tag}", ["serve", "--port", str(port), "--results", "/results",
                                     "--inputs", "/scenarios"],
        name=f"rune-{experiment_id}-master", detach=True, **MASTER_CONTAINER,
        environment={"RUNE_TOKEN": TOKEN},
        labels=experiment_labels(experiment_id, **{"rune.role": "master"}),
        volumes={"/var/run/docker.sock": {"bind": "/var/run/docker.sock", "mode": "rw"},
                 str(repo_root / "scenarios"): {"bind": "/scenarios", "mode": "ro"},
                 str(results): {"bind": "/results", "mode": "rw"}})
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30,
                          headers={"Authorization": f"Bearer {TOKEN}"})
    try:
        wait_for(lambda: _answers(client), 60, lambda: master.logs().decode()[-2000:])
        assert httpx.get(f"http://127.0.0.1:{port}/v1/experiments").status_code == 401
        body = {"scenario": "/scenarios/scenario2/scenario.yaml",
                "definition": "/scenarios/scenario2/experiment.rune", "mode": "fast"}
        exp = client.post("/v1/experiments", json=body).json()["id"]
        assert client.post(f"/v1/experiments/{exp}/start").status_code == 200
        t0 = time.monotonic()
        final = wait_for(lambda: (s := client.get(f"/v1/experiments/{exp}").json())["state"]
                         in ("stopped", "failed") and s, 300, "the run to end")
        assert final["state"] == "stopped", final["why"]
        assert final["shaper_backend"] in ("netem", "nfqueue")
        (folder,) = results.glob("scenario2-*")
        summary = json.loads((folder / "summary.json").read_text())
        assert summary["arrived"] == 2 and summary["collisions"] == 0, summary
        assert time.monotonic() - t0 < 300
        assert client.delete(f"/v1/experiments/{exp}").status_code == 204
        assert_nothing_left(docker_client, exp)
    finally:
        master.remove(force=True)


def _answers(client: httpx.Client) -> bool:
    try:
        return client.get("/v1/experiments").status_code == 200
    except httpx.HTTPError:
        return False
