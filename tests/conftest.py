"""Shared fixtures: tiers are marked, never silently skipped.

Tests marked ``docker`` need a running engine and the testbed's images (``make images``); tests
marked ``root`` need root for namespaces, tc and iptables. CI has both. When the engine is absent
the tests fail loudly, unless RUNE_ALLOW_SKIP=1 asks for a skip (for a laptop without Docker).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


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


@pytest.fixture()
def root_user() -> None:
    if os.geteuid() != 0:
        _unavailable("needs root")


@pytest.fixture()
def experiment_id(docker_client) -> Iterator[str]:
    """A fresh experiment id whose labelled resources are removed after the test."""
    from rune_master.runtime import DockerRuntime

    exp = f"t{uuid.uuid4().hex[:8]}"
    yield exp
    DockerRuntime(docker_client).remove(exp)
