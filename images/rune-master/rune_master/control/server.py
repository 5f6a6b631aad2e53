"""``rune serve``: the control API on localhost, with a bearer token the CLI can find; and
``rune view``: the live view's page over a finished run's results folder, with the same token.

The token comes from ``RUNE_TOKEN`` or is generated once and written (mode 0600) to the token
file, ``$XDG_CONFIG_HOME/rune/token`` by default, where ``rune status`` and friends read it.
"""

from __future__ import annotations

import os
import secrets
import socket
from pathlib import Path

import docker
import uvicorn

from rune_master.control.api import control_app
from rune_master.control.inputs import InputFolders
from rune_master.control.testbed import Testbed
from rune_master.site.containers import DockerRuntime


def token_file() -> Path:
    base = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    return base / "rune" / "token"


def token_source() -> str:
    """Where a user finds the control API's token (to sign in to the live view)."""
    return "$RUNE_TOKEN" if os.environ.get("RUNE_TOKEN") else str(token_file())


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


#: The names of this host that no other host reaches.
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


def bind_control_port(port: int, host: str = "127.0.0.1") -> socket.socket:
    """The control API's listening socket, bound now; a taken port is an error naming it."""
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
    except socket.gaierror as e:
        raise SystemExit(f"rune: cannot listen on {host}:{port} for the control API: "
                         f"{e.strerror}") from None
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
    except OSError as e:
        sock.close()
        raise SystemExit(f"rune: cannot listen on {host}:{port} for the control API "
                         f"({e.strerror}); another master may be running: pick a free port "
                         "with --port") from None
    sock.listen(128)
    sock.setblocking(False)
    return sock


def serve(host: str, port: int, compose_dir: Path, results_dir: Path,
          inputs: list[Path] | None = None) -> None:
    token = control_token()
    if host not in LOCAL_HOSTS:
        print(f"rune serve: the control API listens on {host}, beyond this host; "
              "anyone with the token controls the testbed")
    sock = bind_control_port(port, host)
    folders = InputFolders.of(inputs if inputs is not None
                              else [p for p in (Path("scenarios"),) if p.is_dir()])
    testbed = Testbed(DockerRuntime(docker.from_env()), image_tag(), results_dir, compose_dir,
                      inputs=folders)
    app = control_app(testbed, token)
    shown = f"[{host}]" if ":" in host else host
    print(f"rune serve: http://{shown}:{port}/docs (token in {token_file()} or RUNE_TOKEN); "
          f"results in {results_dir}/; experiment files read from {folders.describe()}")
    uvicorn.Server(uvicorn.Config(app, log_level="info")).run(sockets=[sock])


def serve_view(folder: Path, host: str, port: int) -> None:
    """``rune view``: the view's page over one results folder (a replay, with a slider)."""
    from rune_master.control.view_routes import replay_app
    from rune_master.results import ResultsError
    from rune_master.view.replay import Replay

    print(f"rune view: reading {folder} (its run's and Map Manager's logs once; each window of "
          "frames is read and its links computed again when the page asks for it)")
    try:
        replay = Replay(folder)
    except ResultsError as e:
        raise SystemExit(f"rune view: {e}") from None
    token = control_token()
    if host not in LOCAL_HOSTS:
        print(f"rune view: listening on {host}, beyond this host; anyone with the token sees it")
    sock = bind_control_port(port, host)
    print(f"rune view: {replay.steps} steps of {replay.scene.name} ({folder})")
    print(f"rune view: http://{host}:{port}/v1/experiments/{replay.experiment}/view "
          f"(sign in with the token in {token_file()} or RUNE_TOKEN)")
    uvicorn.Server(uvicorn.Config(replay_app(replay, token), log_level="warning")).run(
        sockets=[sock])
