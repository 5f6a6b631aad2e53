"""The live view on the control API: sign-in, the cookie, 401s, CSP, and the live stream.

The control app is the real one over a testbed with a fake engine; the runs are created over
the API and never started, their live view fed by hand (or, in the last test, by the real step
engine with the spaces as coroutines, wired as the engine will call it).
"""

from __future__ import annotations

import asyncio
import json
import re

import httpx
import pytest
from fakes import FakeRuntime
from fastapi.testclient import TestClient
from polling import eventually, within
from rune_text import rune_definition
from test_experiment_run import Endpoint, make_run, space, until_ready_or_over
from view_support import THREE, moving_world

from rune_master.control.api import control_app
from rune_master.control.auth import COOKIE, local_path
from rune_master.control.testbed import Testbed
from rune_master.control.view_routes import CSP
from rune_master.step.engine import StepEngine
from rune_master.view.live import LiveView, Subscription

TOKEN = "view-token-0123456789"
DEFINITION = rune_definition({"rb[01-03]": "local"})


@pytest.fixture()
def served(tmp_path):
    testbed = Testbed(FakeRuntime(), "0.1.0", tmp_path / "results", tmp_path / "compose",
                      write_summary=False)
    app = control_app(testbed, TOKEN)
    client = TestClient(app, follow_redirects=False)
    created = client.post("/v1/experiments", json={"scenario_text": THREE,
                                                   "definition_text": DEFINITION},
                          headers={"Authorization": f"Bearer {TOKEN}"})
    assert created.status_code == 201, created.text
    run = testbed.get(created.json()["id"])
    run.view = LiveView(run.experiment.scenario)  # what ExperimentRun will hold
    return client, testbed, run, app


def sign_in(client: TestClient, next_path: str = "/") -> httpx.Response:
    return client.post("/v1/signin", data={"token": TOKEN, "next": next_path})


def test_without_the_token_every_page_is_the_sign_in_form_with_401_and_every_datum_401(served):
    client, _, run, _ = served
    for path in ("/", f"/v1/experiments/{run.id}/view"):
        r = client.get(path)
        assert r.status_code == 401 and 'action="/v1/signin"' in r.text
        assert r.headers["content-security-policy"].startswith("default-src 'self'")
        assert f'value="{path}"' in r.text  # back here after signing in
    for path in ("/v1/experiments", f"/v1/experiments/{run.id}/view/scene",
                 f"/v1/experiments/{run.id}/view/stream",
                 f"/v1/experiments/{run.id}/view/pair/rb01/rb02",
                 f"/v1/experiments/{run.id}/events"):
        assert client.get(path).status_code == 401, path
    client.cookies.set(COOKIE, "not-the-token")
    assert client.get("/v1/experiments").status_code == 401
    assert client.get("/").status_code == 401


def test_the_script_and_style_are_served_to_anyone_with_the_csp_and_nothing_else_is(served):
    client, _, _, _ = served
    js = client.get("/view/static/view.js")
    css = client.get("/view/static/view.css")
    assert js.status_code == css.status_code == 200
    assert js.headers["content-type"].startswith("text/javascript")
    assert css.headers["content-type"].startswith("text/css")
    assert js.headers["content-security-policy"] == CSP
    assert client.get("/view/static/view.html").status_code == 404
    assert client.get("/view/static/..%2Fauth.py").status_code == 404


def test_the_page_fetches_nothing_from_elsewhere_and_has_no_inline_script_or_style():
    from rune_master.control.view_routes import STATIC

    html = (STATIC / "view.html").read_text()
    js = (STATIC / "view.js").read_text()
    linked = re.findall(r'(?:src|href|action)="([^"]+)"', html)
    assert {"/view/static/view.css", "/view/static/view.js"} <= set(linked)
    assert all(u.startswith("/") and not u.startswith("//") for u in linked), linked
    assert "<script>" not in html and "<style" not in html and " style=" not in html
    assert "http://" not in js and "https://" not in js and "eval(" not in js
    assert "innerHTML" not in js  # text only, never markup from data


def test_signing_in_sets_an_httponly_samesite_strict_cookie_and_goes_back(served):
    client, _, run, _ = served
    wrong = client.post("/v1/signin", data={"token": "nope", "next": "/"})
    assert wrong.status_code == 401 and "wrong token" in wrong.text
    assert "set-cookie" not in wrong.headers
    page = f"/v1/experiments/{run.id}/view"
    r = sign_in(client, page)
    assert r.status_code == 303 and r.headers["location"] == page
    cookie = r.headers["set-cookie"]
    attributes = {a.strip().split("=")[0].lower(): a.strip() for a in cookie.split(";")}
    assert cookie.startswith(f"{COOKIE}={TOKEN};")
    assert "httponly" in attributes and attributes["samesite"].lower() == "samesite=strict"
    assert attributes["path"] == "Path=/"
    assert TOKEN not in r.headers["location"]
    # the cookie now opens the pages and the data, and no page holds the token
    client.cookies.set(COOKIE, TOKEN)
    for path in ("/", page):
        got = client.get(path)
        assert got.status_code == 200 and TOKEN not in got.text
        assert 'data-page="list"' in got.text or 'data-page="view"' in got.text
        assert got.headers["content-security-policy"] == CSP
    assert client.get("/v1/experiments").status_code == 200
    assert client.get(f"/v1/experiments/{run.id}/view/scene").json()["robots"][0]["id"] == "rb01"
    assert client.get("/v1/experiments/nobody/view").status_code == 404
    out = client.post("/v1/signout")
    assert out.status_code == 303 and f"{COOKIE}=" in out.headers["set-cookie"]


def test_the_bearer_header_still_works_and_a_cookie_alone_changes_nothing_without_the_header(
        served):
    client, _, run, _ = served
    bearer = {"Authorization": f"Bearer {TOKEN}"}
    assert client.get("/v1/experiments", headers=bearer).status_code == 200
    assert client.get("/", headers=bearer).status_code == 200
    client.cookies.set(COOKIE, TOKEN)
    # a page of another origin on this host could make the browser send the cookie: not enough
    assert client.post(f"/v1/experiments/{run.id}/pause").status_code == 401
    # the view's own script adds the header: through to the handler (not running: 409)
    assert client.post(f"/v1/experiments/{run.id}/pause",
                       headers={"X-Rune-View": "1"}).status_code == 409


def test_sign_in_goes_back_only_to_a_path_here_and_refuses_a_foreign_page(served):
    client, _, _, _ = served
    assert local_path("//evil.example/x") == "/" and local_path("https://evil.example") == "/"
    assert local_path("/\\evil") == "/" and local_path("/v1/experiments/e1/view") == \
        "/v1/experiments/e1/view"
    assert sign_in(client, "//evil.example/").headers["location"] == "/"
    foreign = client.post("/v1/signin", data={"token": TOKEN, "next": "/"},
                          headers={"Origin": "http://evil.example"})
    assert foreign.status_code == 403 and "set-cookie" not in foreign.headers
    same = client.post("/v1/signin", data={"token": TOKEN, "next": "/"},
                       headers={"Origin": "http://testserver"})
    assert same.status_code == 303


def test_a_run_without_a_live_view_says_so(served):
    client, _, run, _ = served
    del run.view
    r = client.get(f"/v1/experiments/{run.id}/view/scene",
                   headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 409 and "live view" in r.json()["detail"]


def sse(text: str) -> list[dict]:
    return [json.loads(line[6:]) for line in text.splitlines() if line.startswith("data: ")]


def test_the_stream_sends_a_full_frame_then_a_delta_per_step_with_the_runs_info(
        served, monkeypatch):
    _, _, run, app = served
    steps = moving_world(run.experiment.scenario, 5)
    # each time the stream comes back for a frame with none queued, it has sent all it had
    # and waits for the next step: counted around the real Subscription.next
    idle = [0]
    take = Subscription.next

    async def next_frame(self: Subscription, timeout_s: float) -> bytes | None:
        if not self.resync and not self.frames:
            idle[0] += 1
        return await take(self, timeout_s)

    monkeypatch.setattr(Subscription, "next", next_frame)

    async def go() -> httpx.Response:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://testserver",
                                     cookies={COOKIE: TOKEN}) as client:
            got = asyncio.create_task(client.get(f"/v1/experiments/{run.id}/view/stream"))
            # subscribed and the full frame sent: a step observed before would be in it
            await eventually(lambda: idle[0] or got.done(), 10, "the full frame to be sent")
            for k, (world, dq) in enumerate(steps):
                run.view.observe(k, k * 0.25, world, dq)  # queued: a page may be 16 behind
            sent = idle[0]
            await eventually(lambda: idle[0] > sent or got.done(), 10,
                             lambda: f"the 5 deltas to be sent ({len(run.view.subscribers)} "
                                     "subscribers)")
            run.state = "stopped"  # the stream ends with the run
            return await within(got, 10, "the stream to end with the run")

    r = asyncio.run(go())
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
    frames = sse(r.text)
    assert frames[0]["f"] == "full" and frames[0]["k"] == -1
    assert frames[0]["info"]["state"] == "created" and frames[0]["info"]["faults"] == []
    assert [f["k"] for f in frames if f["f"] == "d"] == [0, 1, 2, 3, 4]
    assert frames[-1] == {"f": "end"} and frames[-2]["info"]["state"] == "stopped"
    pair = run.view.pair("rb01", "rb02")
    assert pair["steps"] == [0, 1, 2, 3, 4]


def test_the_real_engine_feeds_the_view_through_the_one_call_it_will_make(tmp_path, monkeypatch):
    """ExperimentRun and StepEngine as they are, the spaces as coroutines; ``_record`` wrapped
    to make the call the engine will make (``rune_master.view.live`` says which)."""
    run = make_run(tmp_path, FakeRuntime())
    run.view = LiveView(run.experiment.scenario)
    record = StepEngine._record

    def wired(self, k, t, changed, overrun, world, took, matrix):
        record(self, k, t, changed, overrun, world, took, matrix)
        run.view.observe(k, t, world, matrix, self.deltaq.silenced)

    monkeypatch.setattr(StepEngine, "_record", wired)

    async def go() -> None:
        started = asyncio.create_task(run.start(Endpoint().serve))
        await until_ready_or_over(run, started)
        spaces = [asyncio.create_task(space(run.barrier, n, n == "map_manager"))
                  for n in run.experiment.definition.names]
        await started
        await asyncio.gather(*spaces)

    asyncio.run(go())
    full = run.view.full()
    assert full["k"] == run.engine.status.step >= 7
    # the fake Map Manager reports rb01..rb03 at (0, 0), (0, 5), (0, 10), none moving
    assert full["xy"] == [0, 0, 0, 500, 0, 1000] and full["st"] == "www"
    # the run's CONDUITs: rb01 ↔ rb02 both ways (5 m, no loss), rb03 → rb01 one way (100 %)
    links = {p: int(q) for q, ps in full["ln"].items() for p in ps}
    assert links == {0 * 3 + 1: 0, 0 * 3 + 2: 20}
    pair = run.view.pair("rb03", "rb01")
    assert pair["ab"]["linked"][-1] is True and pair["ba"]["linked"][-1] is False
