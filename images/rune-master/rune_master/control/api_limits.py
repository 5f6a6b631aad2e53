"""What bounds a request to the control API: its body's size, and what a 422 may quote of it.

* :class:`BodyLimit` reads at most :data:`MAX_BODY_BYTES` of a body before the app sees it (the
  declared ``Content-Length`` first, then what actually arrives) and answers 413 past it: a 50 MB
  body would otherwise be read whole and parsed on the event loop, and every other request would
  wait for it.
* :func:`validation_problem` is one error of a 422: where and what, and the offending value only
  when it is a short, finite scalar. Quoting the input whole echoes a megabyte back, and a NaN
  or an infinity (which JSON cannot carry) made building the answer itself fail with a 500.
"""

from __future__ import annotations

import json
import math
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from rune_master.definitions.files import MAX_INPUT_BYTES

#: The largest request body: both input files inline at their largest, and room for the rest.
MAX_BODY_BYTES = 2 * MAX_INPUT_BYTES + 64 * 1024
#: Longest string a 422 quotes back.
QUOTED_CHARS = 80


class BodyLimit:
    """ASGI middleware: a request body over ``max_bytes`` is answered 413 before the app runs."""

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.max_bytes):
            await self._too_large(send)
            return
        chunks: list[bytes] = []
        size, more = 0, True
        while more:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._too_large(send)
                return
            chunks.append(chunk)
            more = message.get("more_body", False)
        first: Message | None = {"type": "http.request", "body": b"".join(chunks),
                                 "more_body": False}

        async def replay() -> Message:
            nonlocal first
            if first is not None:
                message, first = first, None
                return message
            return await receive()  # after the body: a disconnect, for streaming answers

        await self.app(scope, replay, send)

    async def _too_large(self, send: Send) -> None:
        body = json.dumps({"detail": f"the request body is over {self.max_bytes:,} bytes"})
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body.encode()})


def _quotable(value: Any) -> bool:
    if value is None or isinstance(value, bool | int):
        return True
    if isinstance(value, float):
        return math.isfinite(value)
    return isinstance(value, str) and len(value) <= QUOTED_CHARS


def validation_problem(error: dict[str, Any]) -> dict[str, Any]:
    """One pydantic error as a 422 item that JSON can always carry."""
    problem = {"loc": [str(p) if not isinstance(p, int) else p for p in error.get("loc", ())],
               "msg": str(error.get("msg", "invalid")), "type": str(error.get("type", ""))}
    if "input" in error and _quotable(error["input"]):
        problem["input"] = error["input"]
    return problem
