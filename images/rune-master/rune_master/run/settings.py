"""One run's settings: its mode, where its results go, the shaper it asks for, its timeouts."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from rune_master.defaults import COMPOSE_DIR, SPACE_PORT, TIMEOUTS, Timeouts
from rune_master.site.bringup import BRINGUP_CONCURRENCY
from runespace.scenario import Capture


@dataclass
class RunSettings:
    image_tag: str
    mode: str
    results_dir: Path  # this run's folder: run.json, scenario.json, logs/<id>/, summary, plots
    space_port: int = SPACE_PORT
    timeouts: Timeouts = TIMEOUTS  # every timeout of the run (rune_master.defaults.Timeouts)
    shaper_backend: str = "auto"
    bringup_concurrency: int = BRINGUP_CONCURRENCY  # spaces started at once (one engine)
    profile: tuple[str, ...] = ()  # spaces whose step loop runs under cProfile
    compose_dir: Path = COMPOSE_DIR
    write_summary: bool = True  # summary.json and the plots, once the run is over
    mcap: bool = False  # run.mcap in the results folder, once the run is over (docs/foxglove.md)
    foxglove_port: int | None = None  # serve Foxglove's WebSocket protocol on 127.0.0.1:PORT
    capture: Capture | None = None  # which robots' packets go to capture.pcapng (none: off)
    #: each node's engine socket, for its agent (a swarm template: ``{{.Node.Hostname}}``)
    node_socket: str = field(default_factory=lambda: os.environ.get(
        "RUNE_NODE_SOCKET", "/var/run/docker.sock"))
