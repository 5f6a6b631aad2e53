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
from collections.abc import AsyncIterator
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
    SpaceStatus,
)
from rune_master.control.auth import token_checker
from rune_master.control.inputs import InputRefused
from rune_master.control.testbed import Testbed, UnknownExperiment
from rune_master.control.view_routes import view_routes
from rune_master.definitions import DefinitionError, FaultModel
from rune_master.run.lifecycle import ExperimentRun, InvalidState
from rune_master.step.faults import FaultRejected


def status_of(run: ExperimentRun) -> ExperimentStatus:
    s = run.engine.status if run.engine else None
    spaces = [SpaceStatus(name=sp.name, kind=sp.kind,
                          state="failed" if sp.name in run.barrier.failed else "live",
                          why=run.barrier.failed.get(sp.name))
              for sp in run.experiment.definition.spaces]
    return ExperimentStatus(
        id=run.id, state=run.state, why=run.why, step=s.step if s else -1,
        emulated_s=s.emulated_s if s else 0.0, mode=run.settings.mode,
        overruns=s.overruns if s else 0, shaper_backend=run.shaper_backend,
        robots_arrived=len(s.arrived) if s else 0, spaces=spaces, results=str(run.folder),
        leftovers=[x.text() for x in run.leftovers], faults_in_force=run.faults.in_force())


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
        return [status_of(r) for r in testbed.runs.values()]

    @app.get("/v1/experiments/{exp_id}", response_model=ExperimentStatus)
    async def status(exp_id: str) -> ExperimentStatus:
        return status_of(testbed.get(exp_id))

    @app.post("/v1/experiments/{exp_id}/start", response_model=ExperimentStatus)
    async def start(exp_id: str) -> ExperimentStatus:
        testbed.start(exp_id)
        return status_of(testbed.get(exp_id))

    @app.post("/v1/experiments/{exp_id}/pause", response_model=ExperimentStatus)
    async def pause(exp_id: str) -> ExperimentStatus:
        testbed.get(exp_id).pause()
        return status_of(testbed.get(exp_id))

    @app.post("/v1/experiments/{exp_id}/resume", response_model=ExperimentStatus)
    async def resume(exp_id: str) -> ExperimentStatus:
        testbed.get(exp_id).resume()
        return status_of(testbed.get(exp_id))

    @app.post("/v1/experiments/{exp_id}/stop", response_model=ExperimentStatus)
    async def stop(exp_id: str) -> ExperimentStatus:
        testbed.get(exp_id).stop()
        return status_of(testbed.get(exp_id))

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
        table = testbed.get(exp_id).deltaq
        return [Link(src=s, dst=d, quality=LinkQuality.of(table.delta_q(s, d)),
                     overridden=(s, d) in table.overrides)
                for s in table.nodes for d in table.peers[s]]

    @app.put("/v1/experiments/{exp_id}/links/{src}/{dst}", response_model=Link)
    async def override(exp_id: str, src: str, dst: str, body: LinkQuality) -> Link:
        table = testbed.get(exp_id).deltaq
        if src == dst:  # as a fault's link: says the same
            raise HTTPException(422, [{"loc": ["path", "dst"], "type": "value_error",
                                       "msg": f"a link from {src!r} to itself"}])
        try:
            table.set_override(src, dst, body.delta_q())
        except KeyError as e:
            raise HTTPException(404, e.args[0]) from None
        return Link(src=src, dst=dst, quality=body, overridden=True)

    @app.delete("/v1/experiments/{exp_id}/links/{src}/{dst}", status_code=204)
    async def clear(exp_id: str, src: str, dst: str) -> Response:
        table = testbed.get(exp_id).deltaq
        try:
            if not table.clear_override(src, dst):
                raise HTTPException(404, f"no override on {src} → {dst}")
        except KeyError as e:
            raise HTTPException(404, e.args[0]) from None
        return Response(status_code=204)


def _faults_routes(app: FastAPI, testbed: Testbed) -> None:
    @app.get("/v1/experiments/{exp_id}/faults", response_model=list[FaultStatus])
    async def faults(exp_id: str) -> list[FaultStatus]:
        """The journal: every fault planned, posted, in force or over, with its outcome."""
        return [FaultStatus(**r) for r in testbed.get(exp_id).faults.journal_json()]

    @app.post("/v1/experiments/{exp_id}/faults", status_code=201,
              response_model=list[FaultStatus])
    async def inject(exp_id: str, body: FaultModel | list[FaultModel]) -> list[FaultStatus]:
        """One fault or a list, as in the scenario's ``faults:``; without ``at_s``: at the next
        step. Checked like the file's, against the faults planned or in force (422)."""
        run = testbed.get(exp_id)
        if run.state not in ("running", "paused"):
            raise InvalidState(f"experiment {exp_id} is {run.state}; faults go into a running "
                               "one (a scenario's faults: list plans them before)")
        models = body if isinstance(body, list) else [body]
        try:
            added = run.faults.post(models)
        except FaultRejected as e:
            raise HTTPException(422, [
                {"loc": ["body", *loc], "msg": message, "type": "value_error"}
                for loc, message in e.problems]) from None
        records = {r["id"]: r for r in run.faults.journal_json()}
        return [FaultStatus(**records[f.id]) for f in added]


def _stream_routes(app: FastAPI, testbed: Testbed) -> None:
    @app.get("/v1/experiments/{exp_id}/events")
    async def events(exp_id: str, since: int = 0) -> StreamingResponse:
        """Server-sent events: everything so far (from ``since``), then live ones."""
        log = testbed.get(exp_id).log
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

    @app.get("/v1/experiments/{exp_id}/logs")
    async def logs(exp_id: str) -> Response:
        data = await asyncio.to_thread(testbed.get(exp_id).logs_tarball)
        return Response(data, media_type="application/gzip",
                        headers={"Content-Disposition": f'attachment; filename="{exp_id}.tar.gz"'})
