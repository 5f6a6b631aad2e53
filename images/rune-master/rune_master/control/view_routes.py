"""The view over HTTP: its pages and sign-in, and its frames, live and from a results folder.

Pages and sign-in are plain Starlette routes, outside the control API's app-wide token
dependency, so that each can answer a browser that is not signed in with the sign-in form
itself (status 401). They hold no data and never the token: the page's script asks for
everything with the cookie the form set. The data routes are ordinary API routes behind the
app-wide dependency (bearer header or cookie; 401 without either):

=======================================================  =========  ===============================
``GET /``                                                page       the experiments (401: sign-in)
``GET /v1/experiments/{id}/view``                        page       one experiment (401: sign-in)
``POST /v1/signin``                                      form       token → cookie, 303 to ``next``
``POST /v1/signout``                                     —          clears the cookie
``GET /view/static/{view.js,view.css}``                  open       the page's script and style
``GET /v1/experiments/{id}/view/scene``                  token      robots, obstacles, the field
``GET /v1/experiments/{id}/view/stream``                 token      SSE: a full frame, then deltas
``GET /v1/experiments/{id}/view/pair/{a}/{b}``           token      ΔQ of a pair, now and before
``GET /v1/experiments/{id}/view/frames?window=w``        token      (replay) a window of frames
=======================================================  =========  ===============================

Every page and static file carries ``Content-Security-Policy: default-src 'self'`` (so no
inline script or style, and nothing from another origin).
"""

from __future__ import annotations

import html
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.middleware.gzip import GZipMiddleware
from fastapi.responses import (
    HTMLResponse,
    JSONResponse,
    RedirectResponse,
    Response,
    StreamingResponse,
)

from rune_master.control.auth import COOKIE, authorised, local_path, matches, token_checker
from rune_master.control.testbed import Testbed
from rune_master.view.folder import FolderError
from rune_master.view.frames import encode
from rune_master.view.live import LiveView
from rune_master.view.replay import Replay

STATIC = Path(__file__).parent / "static"
CSP = "default-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
PAGE_HEADERS = {"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff",
                "Referrer-Policy": "no-referrer", "X-Frame-Options": "DENY",
                "Cache-Control": "no-store"}
_STATIC_TYPES = {"view.js": "text/javascript; charset=utf-8",
                 "view.css": "text/css; charset=utf-8"}
#: The sign-in form's body is a token and a path: anything longer is not one.
MAX_SIGNIN_BYTES = 4096
#: How often a live stream looks at the run's state when no step comes (paused, stopping).
TICK_S = 0.5


class Pages:
    """The one HTML file, filled in for the page asked (no data in it, ever)."""

    def __init__(self) -> None:
        self.template = (STATIC / "view.html").read_text(encoding="utf-8")
        self.static = {name: (STATIC / name).read_bytes() for name in _STATIC_TYPES}

    def render(self, page: str, status: int = 200, next_path: str = "/",
               message: str = "") -> HTMLResponse:
        text = (self.template.replace("{{page}}", page)
                .replace("{{next}}", html.escape(next_path, quote=True))
                .replace("{{message}}", html.escape(message)))
        return HTMLResponse(text, status, headers=PAGE_HEADERS)


def page_routes(app: FastAPI, token: str, exists: Callable[[str], bool]) -> None:
    """The pages, the sign-in and the static files (``exists``: is there such an experiment)."""
    pages = Pages()

    def page(request: Request, name: str) -> Response:
        if not authorised(request, token):
            return pages.render("signin", 401, request.url.path)
        return pages.render(name)

    async def index(request: Request) -> Response:
        return page(request, "list")

    async def view(request: Request) -> Response:
        response = page(request, "view")
        if response.status_code == 200 and not exists(request.path_params["exp_id"]):
            return pages.render("missing", 404)
        return response

    async def signin(request: Request) -> Response:
        origin = request.headers.get("origin")
        if origin and origin != "null" and urlsplit(origin).netloc != request.headers.get("host"):
            return pages.render("signin", 403, "/", "sign in from this server's own page")
        body = await request.body()
        form = parse_qs(body[:MAX_SIGNIN_BYTES].decode("utf-8", "replace"), max_num_fields=4)
        target = local_path((form.get("next") or ["/"])[0])
        if len(body) > MAX_SIGNIN_BYTES or not matches((form.get("token") or [None])[0], token):
            return pages.render("signin", 401, target, "wrong token")
        response = RedirectResponse(target, 303, headers={"Cache-Control": "no-store"})
        response.set_cookie(COOKIE, token, path="/", httponly=True, samesite="strict")
        return response

    async def signout(request: Request) -> Response:
        response = RedirectResponse("/", 303)
        response.delete_cookie(COOKIE, path="/", httponly=True, samesite="strict")
        return response

    async def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in pages.static:
            return Response(status_code=404)
        return Response(pages.static[name], media_type=_STATIC_TYPES[name],
                        headers={**PAGE_HEADERS, "Cache-Control": "no-cache"})

    async def favicon(request: Request) -> Response:
        return Response(status_code=204)  # none; said so, not a 404 in the browser's console

    app.add_route("/", index, methods=["GET"])
    app.add_route("/v1/experiments/{exp_id}/view", view, methods=["GET"])
    app.add_route("/v1/signin", signin, methods=["POST"])
    app.add_route("/v1/signout", signout, methods=["POST"])
    app.add_route("/view/static/{name}", static, methods=["GET"])
    app.add_route("/favicon.ico", favicon, methods=["GET"])


# -- live ---------------------------------------------------------------------------------------
def live_view(testbed: Testbed, exp_id: str) -> LiveView:
    view = testbed.live_view(exp_id)  # fed by the step engine, step by step
    if not isinstance(view, LiveView):
        raise HTTPException(409, f"experiment {exp_id} records no live view")
    return view


async def live_frames(testbed: Testbed, exp_id: str, view: LiveView,
                      tick_s: float = TICK_S) -> AsyncIterator[bytes]:
    """Server-sent events: a full frame, then a delta per step; the run's ``info`` whenever it
    changed (with a frame, or alone); ``{"f": "end"}`` once the run is over."""
    sub = view.subscribe()
    shown: dict | None = None
    quiet = 0
    try:
        while True:
            frame = await sub.next(tick_s)
            info = testbed.live_info(exp_id)
            extra = encode(info) if info != shown else None
            shown = info
            if frame is not None:
                yield b"data: " + (b'{"info":' + extra + b"," + frame[1:] if extra else frame) \
                    + b"\n\n"
            elif extra is not None:
                yield b'data: {"f":"info","info":' + extra + b"}\n\n"
            elif (quiet := quiet + 1) % 30 == 0:
                yield b": still here\n\n"
            if testbed.over(exp_id):
                yield b'data: {"f":"end"}\n\n'
                return
    finally:
        sub.close()


def live_routes(app: FastAPI, testbed: Testbed) -> None:
    @app.get("/v1/experiments/{exp_id}/view/scene")
    async def view_scene(exp_id: str) -> dict:
        """What the live view draws that does not change: robots, obstacles, the field."""
        view = live_view(testbed, exp_id)
        return view.scene.to_json("live", experiment=exp_id,
                                  state=testbed.live_info(exp_id)["state"])

    @app.get("/v1/experiments/{exp_id}/view/stream")
    async def view_stream(exp_id: str) -> StreamingResponse:
        """Server-sent events of the live view (rune_master.view.frames has the format)."""
        return StreamingResponse(live_frames(testbed, exp_id, live_view(testbed, exp_id)),
                                 media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store"})

    @app.get("/v1/experiments/{exp_id}/view/pair/{a}/{b}")
    async def view_pair(exp_id: str, a: str, b: str) -> dict:
        """ΔQ of a → b and b → a at each of the last steps kept (oldest first)."""
        try:
            return live_view(testbed, exp_id).pair(a, b)
        except KeyError as e:
            raise HTTPException(404, e.args[0]) from None


def view_routes(app: FastAPI, testbed: Testbed, token: str) -> None:
    """Everything of the live view on the control API."""
    page_routes(app, token, lambda exp_id: exp_id in testbed.runs)
    live_routes(app, testbed)


# -- replay -------------------------------------------------------------------------------------
def replay_app(replay: Replay, token: str) -> FastAPI:
    """``rune view``'s server: the same pages over one results folder. The frames come a
    window at a time (``?window=w``; the scene says how many frames a window holds), made in
    a worker thread, so a window being made holds up no other request; a bad line met only
    then is a 500 whose JSON names the file and the line."""
    app = FastAPI(title="rune view", version="0.1.0", openapi_url=None, docs_url=None,
                  redoc_url=None, dependencies=[Depends(token_checker(token))])
    app.add_middleware(GZipMiddleware, minimum_size=2048)
    page_routes(app, token, lambda exp_id: exp_id == replay.experiment)

    def check(exp_id: str) -> None:
        if exp_id != replay.experiment:
            raise HTTPException(404, f"no experiment {exp_id!r}")

    @app.exception_handler(FolderError)
    async def bad_folder(request: Request, e: FolderError) -> JSONResponse:
        return JSONResponse(e.as_json(), 500)

    @app.get("/v1/experiments")
    async def experiments() -> list[dict]:
        return [replay.status()]

    @app.get("/v1/experiments/{exp_id}/view/scene")
    async def scene(exp_id: str) -> JSONResponse:
        check(exp_id)
        return JSONResponse(replay.scene_json())

    @app.get("/v1/experiments/{exp_id}/view/frames")
    def frames(exp_id: str, window: int = 0) -> Response:
        check(exp_id)
        try:
            body = replay.window_json(window)
        except IndexError as e:
            raise HTTPException(404, str(e)) from None
        return Response(body, media_type="application/json")

    @app.get("/v1/experiments/{exp_id}")
    async def status(exp_id: str) -> dict:
        check(exp_id)
        return replay.status()

    return app
