"""The master's defaults, each written once (the CLI, the API and the run all read them here).

Kept free of imports so that ``rune --help`` and ``rune validate`` load nothing heavy.
"""

from __future__ import annotations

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
#: Where the compose file of each experiment is written (``<dir>/<id>/docker-compose.yml``).
COMPOSE_DIR = Path("compose/generated")
#: How long a space told to stop may take to exit before the next one is told (spaces stop one
#: at a time, here and on every node's agent: see ``ExperimentRun._stop_spaces``).
SPACE_EXIT_TIMEOUT_S = 10.0
