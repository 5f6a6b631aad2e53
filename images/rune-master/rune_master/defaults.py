"""The master's defaults, each written once (the CLI, the API and the run all read them here).

Kept free of imports so that ``rune --help`` and ``rune validate`` load nothing heavy.
"""

from __future__ import annotations

from pathlib import Path

#: The control API's port on 127.0.0.1 (``rune serve``, and ``rune run`` while it runs).
CONTROL_PORT = 8470
#: The space endpoint's port, on each experiment's own management gateway address.
SPACE_PORT = 8471
#: Where each run's results folder is made (``<dir>/<scenario>-<UTC time>/``).
RESULTS_DIR = Path("results")
#: Where the compose file of each experiment is written (``<dir>/<id>/docker-compose.yml``).
COMPOSE_DIR = Path("compose/generated")
