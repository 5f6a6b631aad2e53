"""Teardown by label: what ``rune down`` and ``make down`` do.

It needs no state from a master that may have died: everything the testbed made is found by its
labels (:mod:`rune_master.labels`). Order matters: containers first (they hold the networks).
"""

from __future__ import annotations

from dataclasses import dataclass

import docker

from rune_master.runtime import DockerRuntime


@dataclass(frozen=True)
class Removed:
    containers: list[str]
    networks: list[str]
    volumes: list[str]
    failed: list[str]

    def summary(self) -> str:
        text = (f"removed {len(self.containers)} containers, {len(self.networks)} networks, "
                f"{len(self.volumes)} volumes")
        return text + "".join(f"\n{leftover_text(why)}" for why in self.failed)


def leftover_text(why: str) -> str:
    """What to tell a user about a resource teardown could not remove (so far always a network
    whose endpoint count the engine got wrong after removing many containers)."""
    return (f"could not remove {why}\n  (an endpoint the Docker daemon lost track of; "
            "restarting the daemon clears it, then `make down`)")


def down(experiment: str | None = None, client: docker.DockerClient | None = None) -> Removed:
    """Remove every labelled container, network and volume (of one experiment, or all)."""
    runtime = DockerRuntime(client or docker.from_env())
    return Removed(**runtime.remove(experiment))
