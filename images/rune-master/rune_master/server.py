"""``rune serve``: the control API on localhost, with a bearer token the CLI can find.

The token comes from ``RUNE_TOKEN`` or is generated once and written (mode 0600) to the token
file, ``$XDG_CONFIG_HOME/rune/token`` by default, where ``rune status`` and friends read it.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

import docker
import uvicorn

from rune_master.api import control_app
from rune_master.runtime import DockerRuntime
from rune_master.testbed import Testbed

DEFAULT_PORT = 8470


def token_file() -> Path:
    base = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    return base / "rune" / "token"


def control_token(create: bool = True) -> str:
    """The control API's token: RUNE_TOKEN, else the token file (made if ``create``)."""
    if os.environ.get("RUNE_TOKEN"):
        return os.environ["RUNE_TOKEN"]
    path = token_file()
    if path.exists():
        return path.read_text().strip()
    if not create:
        raise SystemExit(f"rune: no token: set RUNE_TOKEN or start `rune serve` (writes {path})")
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token


def image_tag() -> str:
    from importlib.metadata import version

    return version("rune-testbed")


def make_testbed(compose_dir: Path, logs_dir: Path) -> Testbed:
    return Testbed(DockerRuntime(docker.from_env()), image_tag(), compose_dir, logs_dir)


def serve(host: str, port: int, compose_dir: Path, logs_dir: Path) -> None:
    token = control_token()
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"rune serve: the control API listens on {host}, beyond this host; "
              "anyone with the token controls the testbed")
    app = control_app(make_testbed(compose_dir, logs_dir), token)
    print(f"rune serve: http://{host}:{port}/docs (token in {token_file()} or RUNE_TOKEN)")
    uvicorn.run(app, host=host, port=port, log_level="info")
