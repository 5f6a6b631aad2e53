"""The barrier client every space uses: one WebSocket to the master, one round trip per step.

A space is given three things in its environment when the master starts it:
``RUNE_MASTER_URL`` (the master's space endpoint on the management network), ``RUNE_SPACE`` (its
name) and ``RUNE_SPACE_TOKEN`` (its own token; the master refuses a space without it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import httpx
from websockets.sync.client import ClientConnection, connect

from runespace.protocol import Arrive, Release, Report, SpaceConfig, Stop, to_space


class ExperimentStopped(Exception):
    """The master ended the experiment (or declared this space failed)."""


@dataclass(frozen=True)
class SpaceIdentity:
    master_url: str  # http://host:port
    space: str
    token: str

    @classmethod
    def from_env(cls) -> SpaceIdentity:
        try:
            return cls(os.environ["RUNE_MASTER_URL"].rstrip("/"), os.environ["RUNE_SPACE"],
                       os.environ["RUNE_SPACE_TOKEN"])
        except KeyError as missing:
            raise SystemExit(f"space: environment variable {missing} is not set; spaces are "
                             "started by the rune master, which sets it") from None

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}


def fetch_config(me: SpaceIdentity, timeout_s: float = 10.0) -> SpaceConfig:
    """The space's configuration, from the master."""
    response = httpx.get(f"{me.master_url}/v1/spaces/self", headers=me.headers, timeout=timeout_s)
    response.raise_for_status()
    return SpaceConfig.model_validate_json(response.content)


class BarrierClient:
    """Arrive at barrier k and wait for its release, over one persistent connection."""

    def __init__(self, me: SpaceIdentity, open_timeout_s: float = 30.0) -> None:
        ws_url = "ws" + me.master_url.removeprefix("http") + "/v1/spaces/barrier"
        self._ws: ClientConnection = connect(ws_url, additional_headers=me.headers,
                                             open_timeout=open_timeout_s, compression=None,
                                             ping_interval=None,
                                             max_size=2**24)

    def arrive(self, step: int, report: Report | None = None) -> Release:
        """Block until the master releases barrier ``step``; raise when it stops us instead."""
        self._ws.send(Arrive(step=step, report=report).model_dump_json())
        reply = to_space.validate_json(self._ws.recv())
        if isinstance(reply, Stop):
            raise ExperimentStopped(reply.reason)
        if reply.step != step:
            raise RuntimeError(f"master released barrier {reply.step}, expected {step}")
        return reply

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> BarrierClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
