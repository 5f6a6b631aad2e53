"""The master's defaults, each written once (the CLI, the API and the run all read them here).

Kept free of the project's imports so that ``rune --help`` and ``rune validate`` load nothing heavy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

#: The control API's port on 127.0.0.1 (``rune serve``, and ``rune run`` while it runs).
CONTROL_PORT = 8470
#: The space endpoint's port, on each experiment's own management gateway address (one host),
#: or on each node's address, where its agent relays the barrier (several).
SPACE_PORT = 8471
#: Where the agents of an experiment that spans nodes connect to the master.
AGENT_PORT = 8472
#: ``rune view``'s port on 127.0.0.1 (a replay of a results folder), clear of a running master.
VIEW_PORT = 8473
#: Where each run's results folder is made (``<dir>/<scenario>-<UTC time>/``).
RESULTS_DIR = Path("results")
#: A run's fault journal in its results folder: each transition of a fault, one JSON line.
FAULTS_FILE = "faults.jsonl"
#: Where the compose file of each experiment is written (``<dir>/<id>/docker-compose.yml``).
COMPOSE_DIR = Path("compose/generated")


@dataclass(frozen=True)
class SwarmTimeouts:
    """The timeouts of a run across the nodes of a swarm (``Timeouts.swarm``)."""

    #: every node's agent says hello within this, once its service is deployed
    agents_hello_s: float = 120.0
    #: an agent applies one step's ΔQ within this, or its node counts as lost (a full reprogram
    #: of 110 robots takes tens of milliseconds)
    agent_shape_s: float = 5.0
    #: an agent kills, pauses or thaws one container within this
    agent_control_s: float = 30.0
    #: a space's swarm task runs within this (swarm schedules it, its node starts it)
    task_start_s: float = 300.0
    #: the nodes end the tasks of an experiment's removed services within this
    tasks_end_s: float = 30.0


@dataclass(frozen=True)
class Timeouts:
    """Every timeout of a run, each written once: a run holds them in ``RunSettings.timeouts``
    and hands each part the ones it waits by (a test shortens only what it needs)."""

    #: a space that has not arrived at a barrier this long after its release is failed
    barrier_s: float = 10.0
    #: barrier 0 waits for every space to start (imports, config, sockets): on a loaded 2-core
    #: host 100 Python processes take minutes, so it grows with the number of spaces
    first_barrier_s: float = 120.0
    first_barrier_per_space_s: float = 1.0
    #: a space told to stop may take this long to exit before the next one is told (spaces stop
    #: one at a time, on one engine and on every node: ``rune_master.site.node``)
    space_exit_s: float = 10.0
    #: ``DELETE /v1/experiments/{id}`` waits this long for the run's teardown, then cancels it
    delete_s: float = 300.0
    swarm: SwarmTimeouts = field(default_factory=SwarmTimeouts)

    def first_barrier(self, spaces: int) -> float:
        """Barrier 0's timeout for ``spaces`` spaces."""
        return self.first_barrier_s + self.first_barrier_per_space_s * spaces


#: The timeouts a run has unless its settings say otherwise.
TIMEOUTS = Timeouts()
