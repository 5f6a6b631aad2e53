"""Shared fixtures: tiers are marked, never silently skipped.

Tests marked ``docker`` need a running engine and the testbed's images (``make images``); tests
marked ``root`` need root for namespaces, tc and iptables. CI has both. When the engine is absent
the tests fail loudly, unless RUNE_ALLOW_SKIP=1 asks for a skip (for a laptop without Docker).
"""

from __future__ import annotations

import os
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
# Test support shared by every tier (namespace lab, packet probes, fakes): not product code.
sys.path.insert(0, str(REPO / "tests" / "support"))


def _unavailable(reason: str) -> None:
    if os.environ.get("RUNE_ALLOW_SKIP") == "1":
        pytest.skip(reason)
    pytest.fail(f"{reason} (set RUNE_ALLOW_SKIP=1 to skip instead)")


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def docker_client():
    import docker

    try:
        client = docker.from_env()
        client.ping()
    except Exception as e:  # any failure to reach the engine means the same thing here
        _unavailable(f"no Docker Engine: {e}")
    return client


@pytest.fixture(scope="session")
def image_tag() -> str:
    import tomllib

    with open(REPO / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["project"]["version"]


@pytest.fixture(scope="session")
def robot_image(docker_client, image_tag) -> str:
    import docker.errors

    ref = f"robot:{image_tag}"
    try:
        docker_client.images.get(ref)
    except docker.errors.ImageNotFound:
        _unavailable(f"image {ref} is missing: run `make images`")
    return ref


@pytest.fixture(scope="session")
def netem_vm():
    """The netem VM harness (``tests/vm``), built by ``make test`` (``tests/vm/build.sh``)."""
    sys.path.insert(0, str(REPO / "tests" / "vm"))
    import netemvm

    reason = netemvm.vm_available()
    if reason is not None:
        _unavailable(f"netem VM: {reason}")
    return netemvm


@pytest.fixture()
def root_user() -> None:
    if os.geteuid() != 0:
        _unavailable("needs root")


@pytest.fixture()
def experiment_id(docker_client) -> Iterator[str]:
    """A fresh experiment id whose labelled resources are removed after the test."""
    from leftovers import remove_and_check

    exp = f"t{uuid.uuid4().hex[:8]}"
    yield exp
    remove_and_check(docker_client, exp)


def pytest_terminal_summary(terminalreporter) -> None:
    """Networks the engine miscounted during the session: its bug, said apart from ours."""
    try:
        from leftovers import ENGINE_MISCOUNTS
    except ImportError:  # the integration tier did not run
        return
    if ENGINE_MISCOUNTS:
        terminalreporter.section("the Docker Engine's own leftovers (moby/moby#42119)")
        for name in ENGINE_MISCOUNTS:
            terminalreporter.write_line(
                f"network {name}: the daemon counts endpoints no container has; not a test's "
                "leftover. Restart the daemon, then `make down`.")


@pytest.fixture()
def chrome(tmp_path):
    """Debian's headless chromium through chromedriver (host/setup.sh installs both)."""
    from browser import CHROMEDRIVER, CHROMIUM, chromium

    for path in (CHROMIUM, CHROMEDRIVER):
        if not path.exists():
            _unavailable(f"no {path}: apt-get install chromium chromium-driver "
                         "(host/setup.sh does)")
    with chromium(tmp_path / "chromium-profile") as driver:
        yield driver
