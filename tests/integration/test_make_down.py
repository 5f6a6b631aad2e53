"""`make down` removes every labelled container, network and volume, as after a crash.

The resources are made here directly through the runtime (as a master would before dying), then
`make down` runs as a user would type it. Nothing labelled may remain.
"""

from __future__ import annotations

import subprocess

import pytest
from leftovers import assert_nothing_left

from rune_master.site.containers import DockerRuntime
from rune_master.site.labels import experiment_labels, selector
from rune_master.site.resources import SpaceSpec
from rune_master.site.subnets import pick_subnets

pytestmark = pytest.mark.docker


def test_make_down_leaves_no_labelled_resource(docker_client, robot_image, experiment_id,
                                               repo_root):
    runtime = DockerRuntime(docker_client)
    for exp in (experiment_id, experiment_id + "b"):
        block = pick_subnets(exp, 1, runtime.used_subnets())[0]
        net = runtime.create_network(exp, f"rune-{exp}-management", "management", block)
        spec = SpaceSpec(experiment=exp, space="rb01", kind="robot", image=robot_image,
                         networks=[net], entrypoint=["sleep"], command=["600"])
        runtime.run_space(spec)
        docker_client.volumes.create(f"rune-{exp}-logs", labels=experiment_labels(exp))
    before = docker_client.containers.list(all=True, filters=selector())
    assert len(before) >= 2

    done = subprocess.run(["make", "down"], cwd=repo_root, capture_output=True, text=True,
                          timeout=300)
    assert "removed" in done.stdout, done.stdout + done.stderr
    # exit 1 only for networks the engine itself will not let go of (restart the daemon)
    assert done.returncode == 0 or "counts endpoints" in done.stdout, done.stdout + done.stderr
    assert_nothing_left(docker_client)
