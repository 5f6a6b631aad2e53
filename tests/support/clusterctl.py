"""Driving ``tests/multihost/cluster.sh`` from tests: a swarm of engines on this one machine.

Test support, not product code.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import docker

SCRIPT = Path(__file__).resolve().parents[1] / "multihost" / "cluster.sh"
RUN_DIR = Path("/run/rune-cluster")
MANAGER = f"unix://{RUN_DIR}/node1.sock"
#: Each node's engine socket, as the testbed's agent is told of it (a swarm template).
NODE_SOCKET = f"{RUN_DIR}/{{{{.Node.Hostname}}}}.sock"


def cluster(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    """Run cluster.sh; dockerds it starts must not hold our pipes (or this would never return)."""
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL, check=False)


def node_client(name: str) -> docker.DockerClient:
    """The engine of one node (``node1`` …)."""
    return docker.DockerClient(base_url=f"unix://{RUN_DIR}/{name}.sock")
