"""The space endpoint: what the spaces (and only they) reach on an experiment's management network.

* ``GET /v1/spaces/self`` → the space's :class:`~runespace.protocol.SpaceConfig` (once, at start);
* ``/v1/spaces/barrier``  → one WebSocket per space for the whole run (:mod:`runespace.protocol`).

Both need the space's own token (``Authorization: Bearer``) and the space's statement of the
protocol version it speaks (``Rune-Protocol``, :data:`~runespace.protocol.PROTOCOL_VERSION`);
every answer states the master's. A space of another version (or none) is refused with a 400
naming both and is failed in the barrier at once, so the run goes on without it (on the
configuration request once the run is ready: a container that exits during bring-up would take
its namespace with it before the master has finished with it).

Why not the control API's FastAPI/uvicorn stack: a barrier round is one small message each way
for every space, and with 100+ spaces on two cores the per-message cost of the ASGI layers (and
of a task per connection) was most of the round (``make bench-barrier``: p99 37 ms with uvicorn,
28 ms with the ``websockets`` asyncio server). Here each connection is an :class:`asyncio.Protocol`
driving the ``websockets`` library's Sans-I/O :class:`~websockets.server.ServerProtocol` for the
handshake and every frame but plain data frames, which :mod:`runespace.wsframes` takes: an
arrival is handled inside ``data_received`` with no task, and a release writes the same
pre-encoded frame to every space (server frames are unmasked, so one encoding fits all).
"""

from __future__ import annotations

import asyncio
import http
import logging
from collections.abc import Callable
from typing import Protocol

from pydantic import ValidationError
from websockets.frames import Opcode
from websockets.http11 import Request
from websockets.protocol import State
from websockets.server import ServerProtocol

from rune_master.step.barrier import Frame, Reply
from rune_master.tokens import bearer_token
from runespace.protocol import (
    MAX_MESSAGE,
    PROTOCOL_HEADER,
    PROTOCOL_VERSION,
    Arrive,
    Report,
    SpaceConfig,
    version_problem,
)
from runespace.wsframes import FrameSplitter, text_frame

log = logging.getLogger(__name__)


class SpacesBarrier(Protocol):
    """The barrier as the endpoint hands it each space's arrival (``StepBarrier``, or a node's
    relay of it)."""

    def arrive_nowait(self, space: str, step: int, report: Report | None,
                      reply: Reply) -> None: ...
    def disconnect(self, space: str, why: str = ...) -> None: ...


class SpaceRun(Protocol):
    """What the endpoint needs of the run a space belongs to (``ExperimentRun``, or a node's
    share of it)."""

    @property
    def barrier(self) -> SpacesBarrier: ...
    @property
    def ready(self) -> asyncio.Event: ...
    def config_for(self, space: str) -> SpaceConfig: ...


#: Find the run and the space a token belongs to (``Testbed.space_of_token``).
TokenLookup = Callable[[str], "tuple[SpaceRun, str] | None"]

CONFIG_PATH = "/v1/spaces/self"
BARRIER_PATH = "/v1/spaces/barrier"
#: Close codes a space sees (4000 + the HTTP status they stand for).
CLOSE_MALFORMED = 4400


def malformed_arrival(data: bytes, error: ValidationError) -> str:
    """Why an arrival is refused: what the space sent, what was wrong, what was expected."""
    first = error.errors()[0]
    where = ".".join(str(p) for p in first.get("loc", ())) or "message"
    sent = data[:80].decode(errors="replace") + ("…" if len(data) > 80 else "")
    return (f"sent a malformed arrival {sent!r}: {where}: {first.get('msg', 'invalid')}; "
            'expected {"type": "arrive", "step": k, "report": null}')


class _Wire:
    """The WebSocket bytes of the last frame sent: a release goes to every space, encoded once."""

    def __init__(self) -> None:
        self._frame: Frame | None = None
        self._bytes = b""

    def of(self, frame: Frame) -> bytes:
        if frame is not self._frame:
            self._frame = frame
            self._bytes = text_frame(frame.data, mask=False)
        return self._bytes


class _SpaceConnection(asyncio.Protocol):
    """One space's TCP connection: an HTTP request, then (for the barrier) WebSocket messages."""

    def __init__(self, lookup: TokenLookup, wire: _Wire) -> None:
        self.lookup = lookup
        self.wire = wire
        self.ws = ServerProtocol(max_size=MAX_MESSAGE)
        self.transport: asyncio.Transport | None = None
        self.run: SpaceRun | None = None
        self.space: str | None = None
        self.stopped = False  # the space was sent a Stop: its going away is no failure
        self.config_task: asyncio.Future[None] | None = None
        self.frames: FrameSplitter | None = None  # once the barrier channel is open

    # -- asyncio.Protocol -------------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]  # (uvloop's is no subclass)

    def data_received(self, data: bytes) -> None:
        if self.frames is None:
            self.ws.receive_data(data)
            self._handle_events()
            return
        for taken, chunk in self.frames.feed(data):
            if taken:
                if self.ws.state is State.OPEN:  # nothing counts after a close frame
                    self._on_arrival(chunk)
            else:
                self.ws.receive_data(chunk)
                self._handle_events()

    def eof_received(self) -> bool:
        self.ws.receive_eof()
        self._handle_events()
        return False  # close our side too

    def connection_lost(self, exc: Exception | None) -> None:
        if self.config_task is not None:
            self.config_task.cancel()
        if self.run is not None and self.space is not None and not self.stopped:
            self.run.barrier.disconnect(self.space)

    # -- HTTP and WebSocket -----------------------------------------------------------------
    def _handle_events(self) -> None:
        for event in self.ws.events_received():
            if isinstance(event, Request):
                self._on_request(event)
            elif event.opcode is Opcode.TEXT or event.opcode is Opcode.BINARY:
                self._on_arrival(event.data)
        self._flush()

    def _on_request(self, request: Request) -> None:
        path = request.path.split("?", 1)[0]
        token = bearer_token(request.headers.get("Authorization", ""))
        found = self.lookup(token) if token else None
        if path not in (CONFIG_PATH, BARRIER_PATH):
            self._respond(http.HTTPStatus.NOT_FOUND, f"no such path {path}")
        elif found is None:
            self._respond(http.HTTPStatus.UNAUTHORIZED, "unknown space token")
        elif path == CONFIG_PATH:
            problem = version_problem(request.headers.get(PROTOCOL_HEADER))
            self.config_task = asyncio.ensure_future(self._send_config(*found, problem))
        elif problem := version_problem(request.headers.get(PROTOCOL_HEADER)):
            self._refuse(*found, problem)
        else:
            response = self.ws.accept(request)
            response.headers[PROTOCOL_HEADER] = str(PROTOCOL_VERSION)
            self.ws.send_response(response)
            if response.status_code == 101:
                self.run, self.space = found
                # A space sends its first frame only after our 101, so the protocol holds
                # no part of a frame: from here the splitter reads the stream.
                self.frames = FrameSplitter(masked=True, max_size=MAX_MESSAGE)

    async def _send_config(self, run: SpaceRun, space: str, problem: str | None) -> None:
        await run.ready.wait()  # the directory is complete once every space is up
        if problem:
            self._refuse(run, space, problem)
        else:
            self._respond(http.HTTPStatus.OK, run.config_for(space).model_dump_json(),
                          "application/json")
        self._flush()

    def _refuse(self, run: SpaceRun, space: str, problem: str) -> None:
        """A space of another protocol version: out of the run now, told why."""
        log.warning("space %s refused: %s", space, problem)
        run.barrier.disconnect(space, problem)
        self._respond(http.HTTPStatus.BAD_REQUEST, f"space {space} {problem}: it is out of "
                      "the run")

    def _respond(self, status: http.HTTPStatus, body: str,
                 content_type: str = "text/plain; charset=utf-8") -> None:
        response = self.ws.reject(status, body)
        del response.headers["Content-Type"]  # Headers is a multi-dict: setting adds a second
        response.headers["Content-Type"] = content_type
        response.headers[PROTOCOL_HEADER] = str(PROTOCOL_VERSION)
        self.ws.send_response(response)

    def _on_arrival(self, data: bytes) -> None:
        if self.run is None or self.space is None or self.stopped:
            return
        try:
            arrive = Arrive.model_validate_json(data)
        except ValidationError as e:
            why = malformed_arrival(data, e)
            self.run.barrier.disconnect(self.space, why)
            self.stopped = True
            # a close frame's reason is at most 123 bytes of UTF-8
            self.ws.send_close(CLOSE_MALFORMED, why.encode()[:120].decode(errors="ignore"))
            self._flush()
            return
        self.run.barrier.arrive_nowait(self.space, arrive.step, arrive.report, self._reply)

    def _reply(self, frame: Frame) -> None:
        if self.transport is None or self.transport.is_closing() or self.ws.state is not State.OPEN:
            return
        self.transport.write(self.wire.of(frame))
        if frame.stop:
            self.stopped = True

    def _flush(self) -> None:
        assert self.transport is not None
        for data in self.ws.data_to_send():
            if data:
                self.transport.write(data)
            else:  # the protocol is done with this connection (after a response or a close)
                self.transport.close()
                return


class SpaceEndpoint:
    """The space endpoint of one master, bound to a token lookup."""

    def __init__(self, lookup: TokenLookup) -> None:
        self.lookup = lookup
        self._wire = _Wire()

    async def serve(self, host: str, port: int) -> asyncio.Server:
        loop = asyncio.get_running_loop()
        return await loop.create_server(lambda: _SpaceConnection(self.lookup, self._wire),
                                        host, port, reuse_address=True)


def serve_spaces_task(lookup: TokenLookup, host: str, port: int) -> asyncio.Task:
    """Serve the endpoint until the task is cancelled (the run's lifetime)."""

    async def serve() -> None:
        server = await SpaceEndpoint(lookup).serve(host, port)
        async with server:
            await server.serve_forever()

    return asyncio.create_task(serve(), name=f"space endpoint {host}:{port}")
