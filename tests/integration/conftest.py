"""Fixtures of the integration tier: a real master serving real HTTP on localhost."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import httpx
import pytest
import uvicorn
from leftovers import assert_nothing_left

from rune_master.control.api import control_app
from rune_master.control.inputs import InputFolders
from rune_master.control.testbed import Testbed
from rune_master.site.containers import DockerRuntime

TOKEN = "test-token-123"


@pytest.fixture()
def master(docker_client, robot_image, image_tag, tmp_path, root_user, repo_root
           ) -> Iterator[tuple[httpx.Client, Testbed, object]]:
    """(client with the token, the testbed, tmp_path); every labelled resource goes after.
    Requests may name files below the shipped scenarios and tmp_path."""
    testbed = Testbed(DockerRuntime(docker_client), image_tag, tmp_path / "results",
                      tmp_path / "compose",
                      inputs=InputFolders.of([repo_root / "scenarios", tmp_path]))
    config = uvicorn.Config(control_app(testbed, TOKEN), host="127.0.0.1", port=0,
                            log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    port = server.servers[0].sockets[0].getsockname()[1]
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}",
                          headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60)
    yield client, testbed, tmp_path
    ids = list(testbed.runs)  # this test's experiments (others may be running on the engine)
    server.should_exit = True  # the lifespan's end deletes every run: each tears itself down
    thread.join(300)
    assert not thread.is_alive(), "the master did not shut down within 300 s"
    for exp in ids:
        assert_nothing_left(docker_client, exp)
