"""The barrier client every space uses: one WebSocket to the master, one round trip per step.

A space is given three things in its environment when the master starts it:
``RUNE_MASTER_URL`` (the master's space endpoint on the management network), ``RUNE_SPACE`` (its
name) and ``RUNE_SPACE_TOKEN`` (its own token; the master refuses a space without it). It
states the protocol version it speaks on both of its requests (``Rune-Protocol``); an answer
from a master of another version is :class:`~runespace.protocol.ProtocolMismatch`, never
retried.
"""

from __future__ import annotations

import contextlib
import http.client
import os
import socket
from collections import deque
from dataclasses import dataclass
from urllib.parse import urlsplit

from websockets.client import ClientProtocol
from websockets.frames import DATA_OPCODES, Frame, Opcode
from websockets.http11 import Response
from websockets.protocol import State
from websockets.uri import parse_uri

from runespace.protocol import (
    MAX_MESSAGE,
    PROTOCOL_HEADER,
    PROTOCOL_VERSION,
    ProtocolMismatch,
    Release,
    Report,
    SpaceConfig,
    Stop,
    decode_to_space,
    encode_arrive,
    stated_version,
)
from runespace.wsframes import FrameSplitter, text_frame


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
        """What every request of a space carries: its token and its protocol version."""
        return {"Authorization": f"Bearer {self.token}", PROTOCOL_HEADER: str(PROTOCOL_VERSION)}


#: What a start-up retries: the master not answering yet, or answering that it is not ready.
TRANSIENT_ERRORS: tuple[type[Exception], ...] = (OSError, http.client.HTTPException)


class ConfigRefused(ConnectionError):
    """The master answered the configuration request with an error status."""


def fetch_config(me: SpaceIdentity, timeout_s: float = 10.0) -> SpaceConfig:
    """The space's configuration, from the master: one GET, by the standard library's
    http.client. (httpx did it before; its import brought rich, click, pygments and ssl into
    every space, 11 MiB of resident memory each, for this one request.)"""
    url = urlsplit(me.master_url)
    connection = http.client.HTTPConnection(url.hostname or "", url.port, timeout=timeout_s)
    try:
        connection.request("GET", "/v1/spaces/self", headers=me.headers)
        response = connection.getresponse()
        body = response.read()
    finally:
        connection.close()
    text = body[:300].decode(errors="replace")
    check_master_version(response.getheader(PROTOCOL_HEADER), response.status, text)
    if response.status != 200:
        raise ConfigRefused(f"GET {me.master_url}/v1/spaces/self: {response.status} {text}")
    config = SpaceConfig.model_validate_json(body)
    if config.protocol != PROTOCOL_VERSION:
        raise ProtocolMismatch(PROTOCOL_VERSION, config.protocol, "in its configuration")
    return config


def check_master_version(header: str | None, status: int, body: str) -> None:
    """Raise :class:`ProtocolMismatch` when the master's answer states another version than
    ours, or none while refusing us (a master that speaks no version at all)."""
    master = stated_version(header)
    if master == PROTOCOL_VERSION or (master is None and status < 400):
        return
    if master is not None or "protocol" in body:
        raise ProtocolMismatch(PROTOCOL_VERSION, master, f"{status} {body}")


class BarrierClient:
    """Arrive at barrier k and wait for its release, over one persistent WebSocket.

    The socket is driven from the calling thread: one ``send`` and one blocking ``recv`` per
    step. The ``websockets`` library's Sans-I/O protocol does the handshake and every frame that
    is not a plain data frame (:mod:`runespace.wsframes` takes those; its threaded sync client
    woke a reader thread and then the caller for every message, and with 100+ spaces on two
    cores those wake-ups were most of a barrier round).
    """

    def __init__(self, me: SpaceIdentity, open_timeout_s: float = 30.0) -> None:
        ws_url = "ws" + me.master_url.removeprefix("http") + "/v1/spaces/barrier"
        uri = parse_uri(ws_url)
        self._protocol = ClientProtocol(uri, max_size=MAX_MESSAGE)
        self._sock = socket.create_connection((uri.host, uri.port), timeout=open_timeout_s)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        request = self._protocol.connect()
        request.headers.update(me.headers)
        self._protocol.send_request(request)
        self._flush()
        response: Response | None = None
        while response is None:
            response = next((e for e in self._receive_with_protocol()
                             if isinstance(e, Response)), None)
        if self._protocol.handshake_exc is not None:
            self._sock.close()
        try:
            check_master_version(response.headers.get(PROTOCOL_HEADER), response.status_code,
                                 (response.body or b"").decode(errors="replace")[:300])
        except ProtocolMismatch:
            self._sock.close()
            raise
        if self._protocol.handshake_exc is not None:
            raise ConnectionError(f"the master refused the barrier channel of {me.space}: "
                                  f"{self._protocol.handshake_exc}")
        # The master sends nothing after its 101 until it answers the first arrival, so the
        # protocol holds no bytes of a frame: from here the splitter reads the stream.
        self._frames = FrameSplitter(masked=False, max_size=MAX_MESSAGE)
        self._messages: deque[bytes] = deque()
        self._parts: list[bytes] = []  # a fragmented message, as the protocol passes it on
        self._sock.settimeout(None)  # a step may take as long as the master needs

    def arrive(self, step: int, report: Report | None = None) -> Release:
        """Block until the master releases barrier ``step``; raise when it stops us instead."""
        self.send_arrival(step, report)
        return self.receive_release(step)

    def send_arrival(self, step: int, report: Report | None = None) -> None:
        """The first half of :meth:`arrive`: say that this space is at barrier ``step``."""
        if self._protocol.state is not State.OPEN:
            raise ConnectionError(f"the barrier channel is {self._protocol.state.name.lower()}")
        self._sock.sendall(text_frame(encode_arrive(step, report), mask=True))

    def receive_release(self, step: int) -> Release:
        """The second half: the release of barrier ``step`` (raise when it is a Stop)."""
        reply = decode_to_space(self._messages.popleft() if self._messages else self._receive())
        if isinstance(reply, Stop):
            raise ExperimentStopped(reply.reason)
        if reply.step != step:
            raise RuntimeError(f"master released barrier {reply.step}, expected {step}")
        return reply

    def close(self) -> None:
        if self._protocol.state is State.OPEN:
            self._protocol.send_close()
            self._flush()
        self._sock.close()

    def __enter__(self) -> BarrierClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the socket under the protocol ------------------------------------------------------
    def _flush(self) -> None:
        for data in self._protocol.data_to_send():
            if data:
                self._sock.sendall(data)
            else:  # the protocol asks for the TCP connection to be half-closed
                with contextlib.suppress(OSError):  # the master may have closed it already
                    self._sock.shutdown(socket.SHUT_WR)

    def _receive_with_protocol(self, data: bytes | None = None) -> list:
        """Feed ``data`` (default: the next bytes from the socket; ``b""``: the end of the
        stream) to the protocol; its events."""
        if data is None:
            data = self._sock.recv(1 << 16)
        if data:
            self._protocol.receive_data(data)
        else:
            self._protocol.receive_eof()
        self._flush()  # a close frame or a pong the protocol answers by itself
        events = self._protocol.events_received()
        if not events and (not data or self._protocol.state is State.CLOSED):
            raise ConnectionError("the master closed the barrier channel: "
                                  f"{self._protocol.close_exc}")
        return events

    def _receive(self) -> bytes:
        """The next message from the socket; what came with it waits in ``_messages``."""
        while not self._messages:
            data = self._sock.recv(1 << 16)
            if not data:
                self._receive_with_protocol(b"")
                raise ConnectionError("the master closed the barrier channel: "
                                      f"{self._protocol.close_exc}")
            for taken, chunk in self._frames.feed(data):
                if taken:
                    self._messages.append(chunk)
                    continue
                for frame in self._receive_with_protocol(chunk):
                    if isinstance(frame, Frame) and (frame.opcode in DATA_OPCODES
                                                     or frame.opcode is Opcode.CONT):
                        self._parts.append(frame.data)
                        if frame.fin:
                            self._messages.append(b"".join(self._parts))
                            self._parts = []
        return self._messages.popleft()
