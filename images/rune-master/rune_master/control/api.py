"""The two HTTP faces of the master.

* The **control API** (``control_app``): for the researcher. Bound to 127.0.0.1 by default; every
  call needs ``Authorization: Bearer <token>`` (``RUNE_TOKEN``, or the token file ``rune serve``
  writes for the CLI), or the cookie the live view's sign-in sets (:mod:`rune_master.view`:
  the pages at ``/`` and ``/v1/experiments/{id}/view``). OpenAPI at ``/docs``.
* The **space endpoint** (:mod:`rune_master.step.space_endpoint`): for the spaces only, bound to an
  experiment's management network; each space presents its own token.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response, StreamingResponse
from starlette.middleware import Middleware

from rune_master.control.api_limits import MAX_BODY_BYTES, BodyLimit, validation_problem
from rune_master.control.api_models import (
    ExperimentCreate,
    ExperimentCreated,
    ExperimentStatus,
    FaultStatus,
    Link,
    LinkQuality,
    Problem,
)
from rune_master.control.auth import token_checker
from rune_master.control.inputs import InputRefused
from rune_master.control.testbed import Testbed, UnknownExperiment
from rune_master.control.view_routes import view_routes
from rune_master.definitions import DefinitionError, FaultModel
from rune_master.run.lifecycle import InvalidState
from rune_master.step.faults import FaultRejected

PCAPNG = "application/x-pcapng"
MAX_CAPTURE_SPACES = 256
CAPTURE_POLL_S = 0.05  # a live capture reader's wait when nothing is queued for it


def control_app(testbed: Testbed, token: str) -> FastAPI:
    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        yield
        await testbed.close()  # a master that exits leaves nothing running

    app = FastAPI(title="rune master", version="0.1.0", lifespan=lifespan,
                  middleware=[Middleware(BodyLimit, max_bytes=MAX_BODY_BYTES)],
                  dependencies=[Depends(token_checker(token))],  # bearer or cookie
                  responses={400: {"description": "the body is not JSON at all"},
                             401: {"model": Problem, "description": "no or wrong token"},
                             404: {"model": Problem, "description": "no such experiment"},
                             409: {"model": Problem, "description": "not in this state"},
                             422: {"description": "invalid input; names the field"}},
                  description="Control of RUNE-like experiments: networked robots in containers "
                              "over an emulated WLAN.")

    @app.exception_handler(UnknownExperiment)
    async def _unknown(_: Request, e: UnknownExperiment) -> JSONResponse:
        return JSONResponse({"detail": f"no experiment {e.args[0]!r}"}, 404)

    @app.exception_handler(InvalidState)
    async def _state(_: Request, e: InvalidState) -> JSONResponse:
        return JSONResponse({"detail": str(e)}, 409)

    @app.exception_handler(DefinitionError)
    async def _definition(_: Request, e: DefinitionError) -> JSONResponse:
        return JSONResponse({"detail": [str(p) for p in e.problems]}, 422)

    @app.exception_handler(InputRefused)
    async def _refused(_: Request, e: InputRefused) -> JSONResponse:
        return JSONResponse({"detail": [{"loc": ["body", e.field], "msg": e.message,
                                         "type": "value_error"}]}, 422)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, e: RequestValidationError) -> JSONResponse:
        return JSONResponse({"detail": [validation_problem(err) for err in e.errors()]}, 422)

    @app.post("/v1/experiments", status_code=201, response_model=ExperimentCreated,
              responses={413: {"description": f"the body is over {MAX_BODY_BYTES:,} bytes"}})
    async def create(body: ExperimentCreate) -> ExperimentCreated:
        """Both files as inline text (``scenario_text``, ``definition_text``) or as paths below
        the folders the master reads experiments from (``rune serve --inputs``); read and
        parsed off the event loop, one request at a time."""
        return ExperimentCreated(id=(await testbed.create_in_thread(body)).id)

    @app.get("/v1/experiments", response_model=list[ExperimentStatus])
    async def list_all() -> list[ExperimentStatus]:
        return testbed.statuses()

    @app.get("/v1/experiments/{exp_id}", response_model=ExperimentStatus)
    async def status(exp_id: str) -> ExperimentStatus:
        return testbed.status(exp_id)

    def action(name: str, act: Callable[[str], object], what: str) -> None:
        """``POST /v1/experiments/{id}/<name>``: ``act`` on it, then its status."""
        async def route(exp_id: str) -> ExperimentStatus:
            act(exp_id)
            return testbed.status(exp_id)

        app.post(f"/v1/experiments/{{exp_id}}/{name}", response_model=ExperimentStatus,
                 name=name, summary=what.split(":")[0], description=what)(route)

    action("start", testbed.start, "Start a created experiment: bring-up, then its steps")
    action("pause", testbed.pause, "Pause a running experiment: the step being made is held")
    action("resume", testbed.resume, "Resume a paused experiment")
    action("stop", testbed.stop, "Stop an experiment: its spaces stop, its logs are kept, "
                                 "everything is torn down")

    @app.delete("/v1/experiments/{exp_id}", status_code=204)
    async def delete(exp_id: str) -> Response:
        await testbed.delete(exp_id)
        return Response(status_code=204)

    _links_routes(app, testbed)
    _faults_routes(app, testbed)
    _stream_routes(app, testbed)
    view_routes(app, testbed, token)
    return app


def _links_routes(app: FastAPI, testbed: Testbed) -> None:
    @app.get("/v1/experiments/{exp_id}/links", response_model=list[Link])
    async def links(exp_id: str) -> list[Link]:
        return testbed.links(exp_id)

    @app.put("/v1/experiments/{exp_id}/links/{src}/{dst}", response_model=Link)
    async def override(exp_id: str, src: str, dst: str, body: LinkQuality) -> Link:
        try:
            return testbed.set_link(exp_id, src, dst, body)
        except ValueError as e:  # as a fault's link says it
            raise HTTPException(422, [{"loc": ["path", "dst"], "type": "value_error",
                                       "msg": str(e)}]) from None
        except UnknownExperiment:
            raise
        except KeyError as e:
            raise HTTPException(404, e.args[0]) from None

    @app.delete("/v1/experiments/{exp_id}/links/{src}/{dst}", status_code=204)
    async def clear(exp_id: str, src: str, dst: str) -> Response:
        try:
            cleared = testbed.clear_link(exp_id, src, dst)
        except UnknownExperiment:
            raise
        except KeyError as e:
            raise HTTPException(404, e.args[0]) from None
        if not cleared:
            raise HTTPException(404, f"no override on {src} → {dst}")
        return Response(status_code=204)


def _faults_routes(app: FastAPI, testbed: Testbed) -> None:
    @app.get("/v1/experiments/{exp_id}/faults", response_model=list[FaultStatus])
    async def faults(exp_id: str) -> list[FaultStatus]:
        """The journal: every fault planned, posted, in force or over, with its outcome."""
        return testbed.faults(exp_id)

    @app.post("/v1/experiments/{exp_id}/faults", status_code=201,
              response_model=list[FaultStatus])
    async def inject(exp_id: str, body: FaultModel | list[FaultModel]) -> list[FaultStatus]:
        """One fault or a list, as in the scenario's ``faults:``; without ``at_s``: at the next
        step. Checked like the file's, against the faults planned or in force (422)."""
        try:
            return testbed.post_faults(exp_id, body if isinstance(body, list) else [body])
        except FaultRejected as e:
            raise HTTPException(422, [
                {"loc": ["body", *loc], "msg": message, "type": "value_error"}
                for loc, message in e.problems]) from None


def _stream_routes(app: FastAPI, testbed: Testbed) -> None:
    @app.get("/v1/experiments/{exp_id}/events")
    async def events(exp_id: str, since: int = 0) -> StreamingResponse:
        """Server-sent events: everything so far (from ``since``), then live ones."""
        log = testbed.events(exp_id)
        queue: asyncio.Queue = asyncio.Queue()
        backlog = list(log.events[since:])
        log.subscribers.add(queue)

        async def stream() -> AsyncIterator[bytes]:
            try:
                for event in backlog:
                    yield f"data: {json.dumps(event)}\n\n".encode()
                    if event.get("event") == "finished":
                        return
                while True:
                    event = await queue.get()
                    yield f"data: {json.dumps(event)}\n\n".encode()
                    if event.get("event") == "finished":
                        return
            finally:
                log.subscribers.discard(queue)

        return StreamingResponse(stream(), media_type="text/event-stream")

    @app.get("/v1/experiments/{exp_id}/capture",
             responses={200: {"content": {PCAPNG: {}},
                              "description": "pcapng, as the packets come"}})
    async def capture(exp_id: str, spaces: str | None = None) -> StreamingResponse:
        """The running experiment's capture, live: pcapng (a section header, the interface
        blocks of ``spaces``, comma-separated, or of every captured robot, then each packet
        as it is taken), so that ``curl … | wireshark -k -i -`` works. A reader that falls
        behind is let go (its stream ends); the capture and the run go on (docs/capture.md)."""
        names = [s for s in spaces.split(",") if s] if spaces else None
        if names is not None and len(names) > MAX_CAPTURE_SPACES:
            raise InputRefused("spaces", f"at most {MAX_CAPTURE_SPACES} robots a stream")
        sink, reader = testbed.capture_reader(exp_id, names)

        async def stream() -> AsyncIterator[bytes]:
            try:
                while True:
                    blocks = reader.take()
                    if blocks is None:
                        return
                    if blocks:
                        yield blocks
                    else:
                        await asyncio.sleep(CAPTURE_POLL_S)
            finally:
                sink.unsubscribe(reader)

        return StreamingResponse(stream(), media_type=PCAPNG)

    @app.get("/v1/experiments/{exp_id}/logs")
    async def logs(exp_id: str) -> Response:
        data = await asyncio.to_thread(testbed.logs_tarball, exp_id)
        return Response(data, media_type="application/gzip",
                        headers={"Content-Disposition": f'attachment; filename="{exp_id}.tar.gz"'})
