"""Labels on every resource the testbed makes, so that cleanup never guesses.

Containers, networks and volumes carry ``rune.project``; those of an experiment also carry its id.
``rune down`` (and ``make down``) removes by these labels, so even a master killed with SIGKILL
leaves nothing that cannot be found. Images carry the project label too but are a build cache,
not an experiment's resource: teardown keeps them.
"""

from __future__ import annotations

PROJECT_KEY = "rune.project"
PROJECT = "rune-testbed"
EXPERIMENT_KEY = "rune.experiment"
SPACE_KEY = "rune.space"
ROLE_KEY = "rune.role"  # management network, experiment network, or a space's kind


def experiment_labels(experiment: str, **extra: str) -> dict[str, str]:
    """Labels for a resource that belongs to one experiment."""
    return {PROJECT_KEY: PROJECT, EXPERIMENT_KEY: experiment, **extra}


def selector(experiment: str | None = None) -> dict[str, list[str]]:
    """A Docker ``filters`` value matching the project's resources (of one experiment, or all)."""
    wanted = [f"{PROJECT_KEY}={PROJECT}"]
    if experiment is not None:
        wanted.append(f"{EXPERIMENT_KEY}={experiment}")
    return {"label": wanted}
