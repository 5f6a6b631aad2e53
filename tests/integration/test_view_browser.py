"""The live view in a real browser: Debian's headless chromium, driven by selenium.

Nothing is downloaded at run time: chromium and chromium-driver are Debian's (host/setup.sh),
the driver's path is given, and selenium's own driver manager is told to stay offline. The
pages are served by the real apps under uvicorn on 127.0.0.1 (port 0):

* a replay (``rune view``'s app) of a synthetic scenario 2: signed out the page is the 401
  sign-in form; signed in through it, the slider's end shows both robots at their destinations,
  the canvas has the arrived colour where each is drawn, and no URL the page asked for holds
  the token (the browser's performance log);
* a replay of 100 robots with thousands of links: the page's drawing time per frame, printed;
* the live page over a control API whose run is fed step by step by hand (no Docker);
* the live page over a real scenario 3 run (marked ``docker``): needs the engine, the images,
  and the step engine's call into the view (rune_master.view.live);
* a replay of several windows: the page fetches only those it shows, and agrees with itself
  across their edges.
"""

from __future__ import annotations

import asyncio
import json
import math
import re
import time

import httpx
import pytest
from browser import (
    performance_log,
    requests_made,
    serving,
    sign_in,
    wait_js,
)
from view_support import PAIR, THREE, Decoded, grid_scenario, moving_world, write_run

from rune_master.control.auth import COOKIE
from rune_master.control.view_routes import replay_app
from rune_master.view.replay import Replay

pytestmark = [pytest.mark.browser]

TOKEN = "browser-token-5e1f7a"
#: the page's state colours (view.js COLOURS), as RGB
COLOURS = {"moving": (0x1F, 0x77, 0xB4), "waiting": (0xFF, 0x7F, 0x0E),
           "arrived": (0x2C, 0xA0, 0x2C), "failed": (0xD6, 0x27, 0x28)}


def document_statuses(log: list[dict]) -> list[tuple[str, int]]:
    out = []
    for entry in log:
        message = json.loads(entry["message"])["message"]
        if message["method"] == "Network.responseReceived" \
                and message["params"].get("type") == "Document":
            response = message["params"]["response"]
            out.append((response["url"], response["status"]))
    return out


def drawn_colours(driver) -> list[dict]:
    """Each robot, where it is drawn, and the canvas pixel there (after a draw, in one go)."""
    return driver.execute_script("""
        const rv = window.runeView; rv.draw();
        const ctx = document.getElementById('world').getContext('2d');
        return rv.robots.map((r) => {
          const d = ctx.getImageData(Math.round(r.px), Math.round(r.py), 1, 1).data;
          return {id: r.id, state: r.state, x: r.x, y: r.y, px: r.px, py: r.py, pr: r.pr,
                  rgb: [d[0], d[1], d[2]]};
        });""")


def clear_of_others(robots: list[dict]) -> list[dict]:
    """Robots whose disc no other robot's disc (or id label) covers."""
    out = []
    for r in robots:
        if r["x"] is None or (isinstance(r["x"], float) and math.isnan(r["x"])):
            continue
        if all(math.hypot(r["px"] - o["px"], r["py"] - o["py"]) > 2 * (r["pr"] + o["pr"]) + 40
               for o in robots if o is not r):
            out.append(r)
    return out


def click_robot(driver, robot: dict) -> None:
    """A click on the canvas where ``robot`` is drawn (device scale 1: canvas px = CSS px)."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    canvas = driver.find_element(By.ID, "world")
    size = canvas.size
    ActionChains(driver).move_to_element_with_offset(
        canvas, round(robot["px"] - size["width"] / 2),
        round(robot["py"] - size["height"] / 2)).click().perform()


def pair_rows(driver) -> dict[str, str]:
    return dict(driver.execute_script("""
        return [...document.querySelectorAll('#pair-now tr')].map(
            (tr) => [...tr.children].map((td) => td.textContent));"""))


def assert_no_token_anywhere(driver, token: str = TOKEN) -> None:
    urls = [u for _, u in requests_made(performance_log(driver))]
    assert urls, "the performance log recorded no request"
    assert not [u for u in urls if token in u], urls
    assert token not in driver.page_source
    cookie = next(c for c in driver.get_cookies() if c["name"] == COOKIE)
    assert cookie["httpOnly"] is True and cookie["sameSite"] == "Strict"
    assert driver.execute_script("return document.cookie") == ""  # HttpOnly: no script sees it


def test_replay_signs_in_through_the_form_and_the_slider_end_shows_both_arrived(chrome, tmp_path):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    replay = Replay(write_run(tmp_path / "run", PAIR))
    with serving(replay_app(replay, TOKEN)) as base:
        page = f"{base}/v1/experiments/{replay.experiment}/view"
        assert httpx.get(page).status_code == 401
        sign_in(chrome, page, TOKEN)
        log = performance_log(chrome)
        statuses = document_statuses(log)
        assert (page, 401) in statuses and (page, 200) in statuses, statuses
        assert ("POST", f"{base}/v1/signin") in requests_made(log)
        assert chrome.execute_script("return runeView.mode") == "replay"
        assert chrome.execute_script("return runeView.step") == -1

        chrome.find_element(By.ID, "slider").send_keys(Keys.END)
        last = len(replay.frames) - 1
        wait_js(chrome, f"runeView.frame === {last}", what="the slider's end")
        robots = {r["id"]: r for r in drawn_colours(chrome)}
        assert (robots["rb01"]["x"], robots["rb01"]["y"]) == (20.0, -20.0)
        assert (robots["rb02"]["x"], robots["rb02"]["y"]) == (-20.0, 20.0)
        for r in robots.values():
            assert r["state"] == "arrived" and tuple(r["rgb"]) == COLOURS["arrived"], r
        assert chrome.execute_script("return runeView.step") == replay.frames[-1]["k"]

        # back to the start: both moving at their sources
        chrome.find_element(By.ID, "slider").send_keys(Keys.HOME)
        wait_js(chrome, "runeView.frame === 0")
        chrome.find_element(By.ID, "slider").send_keys(Keys.RIGHT)
        wait_js(chrome, "runeView.frame === 1")
        robots = {r["id"]: r for r in drawn_colours(chrome)}
        assert robots["rb01"]["state"] == "moving"
        assert tuple(robots["rb01"]["rgb"]) == COLOURS["moving"]

        # 10 m apart, 40 steps before they meet: pick both, the pair's loss over recent steps
        chrome.execute_script(f"runeView.seek({last // 2 - 40})")
        robots = {r["id"]: r for r in drawn_colours(chrome)}
        click_robot(chrome, robots["rb01"])
        click_robot(chrome, robots["rb02"])
        assert chrome.execute_script("return runeView.selected") == ["rb01", "rb02"]
        rows = pair_rows(chrome)
        assert rows["loss (worse way)"] == "0 %" and rows["distance"].endswith(" m")
        assert "delay rb01→rb02" in rows  # the watched pair: its ΔQ from the master's log

        chrome.find_element(By.ID, "slider").send_keys(Keys.END)
        wait_js(chrome, f"runeView.frame === {last}")
        shot = tmp_path / "replay-scenario2.png"
        assert chrome.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
        print(f"\nscreenshot: {shot}")
        assert_no_token_anywhere(chrome)
        severe = [e["message"] for e in chrome.get_log("browser") if e["level"] == "SEVERE"]
        # the only error the console has: the sign-in page's own 401
        assert all("status of 401" in m and m.startswith(page) for m in severe), severe


def test_drawing_100_robots_and_thousands_of_links_per_frame(chrome, tmp_path):
    replay = Replay(write_run(tmp_path / "run", grid_scenario(100, spacing=8.5), steps=41))
    with serving(replay_app(replay, TOKEN)) as base:
        sign_in(chrome, f"{base}/v1/experiments/{replay.experiment}/view", TOKEN)
        out = chrome.execute_script("""
            const rv = window.runeView, ms = [], links = [];
            for (let p = 0; p < rv.frames; p++) {
              rv.seek(p); rv.draw(); ms.push(rv.drawMs); links.push(rv.links.length);
            }
            return {ms, links, width: document.getElementById('world').width,
                    height: document.getElementById('world').height};""")
        ms, links = out["ms"][1:], out["links"][1:]
        ms_sorted = sorted(ms)
        mean = sum(ms) / len(ms)
        print(f"\nview draw, 100 robots, {sum(links) / len(links):.0f} links (max {max(links)}), "
              f"canvas {out['width']}x{out['height']}: mean {mean:.1f} ms/frame, median "
              f"{ms_sorted[len(ms) // 2]:.1f}, max {max(ms):.1f} ({len(ms)} frames)")
        assert min(links) > 3000
        # scenario 5 steps every 250 ms: a frame must be drawn well within one
        assert mean < 60, ms
        chrome.save_screenshot(str(tmp_path / "replay-100.png"))


def test_the_live_page_follows_the_stream(chrome, tmp_path):
    """The control API over a fake engine; its run's live view fed a step at a time on the
    server's own loop, as the step engine does."""
    from fakes import FakeRuntime
    from rune_text import rune_definition

    from rune_master.control.api import control_app
    from rune_master.control.testbed import Testbed
    from rune_master.view.live import LiveView

    testbed = Testbed(FakeRuntime(), "0.1.0", tmp_path / "results", tmp_path / "compose",
                      write_summary=False)
    app = control_app(testbed, TOKEN)
    loops: list[asyncio.AbstractEventLoop] = []

    @app.get("/test/loop")
    async def the_loop() -> dict:
        loops.append(asyncio.get_running_loop())
        return {}

    with serving(app) as base:
        api = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"})
        exp = api.post("/v1/experiments", json={
            "scenario_text": THREE,
            "definition_text": rune_definition({"rb[01-03]": "local"})}).json()["id"]
        run = testbed.get(exp)
        run.view = LiveView(run.experiment.scenario)
        api.get("/test/loop")
        steps = moving_world(run.experiment.scenario, 40)

        sign_in(chrome, f"{base}/v1/experiments/{exp}/view", TOKEN)
        assert chrome.execute_script("return runeView.mode") == "live"
        wait_js(chrome, "runeView.frames >= 1", what="the full frame")
        for k in range(10):  # on the server's loop, as the step engine calls it
            world, dq = steps[k]
            loops[0].call_soon_threadsafe(run.view.observe, k, k * 0.25, world, dq)
            time.sleep(0.05)
        wait_js(chrome, "runeView.step === 9", what="step 9")
        assert chrome.execute_script("return runeView.frames") >= 10
        assert chrome.execute_script("return runeView.robots.length") == 3
        robots = drawn_colours(chrome)
        for r in clear_of_others(robots) or robots[:1]:
            assert tuple(r["rgb"]) == COLOURS[r["state"]], r
        assert {r["state"] for r in robots} == {"moving"}
        # pick two robots: their ΔQ both ways, now and over the steps so far
        by_id = {r["id"]: r for r in robots}
        click_robot(chrome, by_id["rb01"])
        click_robot(chrome, by_id["rb02"])
        for k in range(10, 12):
            world, dq = steps[k]
            loops[0].call_soon_threadsafe(run.view.observe, k, k * 0.25, world, dq)
            time.sleep(0.05)
        wait_js(chrome, "document.querySelectorAll('#pair-now tr').length > 5", what="ΔQ")
        rows = pair_rows(chrome)
        assert rows["loss →"].endswith("%") and rows["delay ←"].endswith("ms"), rows
        assert rows["bandwidth →"].endswith("Mb/s")
        # a report with plans (the field the Map Manager's report will carry): drawn, exposed
        from view_support import PlannedReport

        world, dq = steps[12]
        planned = PlannedReport(world.positions, world.velocities,
                                plans={"rb01": [[3.0, 1.5, 0.0], [20.0, 10.0, 8.0]]})
        loops[0].call_soon_threadsafe(run.view.observe, 12, 3.0, planned, dq)
        plans = wait_js(chrome, "runeView.step === 12 && runeView.plans", what="the plan")
        assert plans == {"rb01": [3.0, 1.5, 0.0, 20.0, 10.0, 8.0]}
        # the run's state reaches the page (and the buttons follow it)
        run.state = "paused"
        wait_js(chrome, "runeView.paused === true", what="paused")
        assert chrome.execute_script("return document.getElementById('resume').disabled") \
            is False
        run.state = "stopped"
        wait_js(chrome, "runeView.state === 'stopped'", what="the end")
        chrome.save_screenshot(str(tmp_path / "live-fed.png"))
        assert_no_token_anywhere(chrome)


@pytest.mark.docker
@pytest.mark.root
@pytest.mark.slow
def test_live_view_of_a_real_scenario_3_run(master, repo_root, chrome, tmp_path):
    """A real master running scenario 3 in real time: after signing in the step advances, the
    page has the 10 robots, a robot's pixel has its state's colour, pause holds the step."""
    from selenium.webdriver.common.by import By

    from rune_master.view.live import LiveView

    client, testbed, _ = master
    body = {"scenario": str(repo_root / "scenarios/scenario3/scenario.yaml"),
            "definition": str(repo_root / "scenarios/scenario3/experiment.rune"),
            "mode": "realtime"}
    exp = client.post("/v1/experiments", json=body).json()["id"]
    if not isinstance(getattr(testbed.get(exp), "view", None), LiveView):
        pytest.fail("ExperimentRun has no live view: wire it (rune_master/view/live.py says how)")
    assert client.post(f"/v1/experiments/{exp}/start").status_code == 200
    base = str(client.base_url).rstrip("/")
    page = f"{base}/v1/experiments/{exp}/view"
    assert httpx.get(page).status_code == 401
    assert httpx.get(f"{page}/stream").status_code == 401
    token = client.headers["Authorization"].removeprefix("Bearer ")
    sign_in(chrome, page, token)
    wait_js(chrome, "runeView.step >= 2", 300, "steps to advance")
    first = chrome.execute_script("return runeView.step")
    wait_js(chrome, f"runeView.step >= {first + 4}", 30, "more steps")
    assert chrome.execute_script("return runeView.robots.length") == 10
    robots = clear_of_others(drawn_colours(chrome))
    assert robots, "every robot drawn close to another"
    for r in robots:
        assert tuple(r["rgb"]) == COLOURS[r["state"]], r

    chrome.find_element(By.ID, "pause").click()
    wait_js(chrome, "runeView.paused === true", 30, "paused")
    time.sleep(0.5)
    held = chrome.execute_script("return runeView.step")
    time.sleep(1.5)
    assert chrome.execute_script("return runeView.step") == held, "steps advanced while paused"
    assert client.get(f"/v1/experiments/{exp}").json()["step"] == held
    chrome.save_screenshot(str(tmp_path / "live-scenario3.png"))
    chrome.find_element(By.ID, "resume").click()
    wait_js(chrome, f"runeView.step >= {held + 3}", 30, "steps after resume")
    chrome.find_element(By.ID, "stop").click()
    wait_js(chrome, "['stopped', 'failed'].includes(runeView.state)", 300, "the end")
    assert_no_token_anywhere(chrome, token)


@pytest.mark.docker
@pytest.mark.root
@pytest.mark.slow
def test_replay_of_a_real_scenario_2_run_ends_with_both_robots_at_their_destinations(
        master, repo_root, chrome):
    """A real scenario 2 run to its end (fast), then ``rune view``'s app over its results
    folder alone: the slider's end shows both robots arrived, where the scenario sends them."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    from rune_master.definitions import load_scenario

    client, testbed, _ = master
    folder = repo_root / "scenarios/scenario2"
    exp = client.post("/v1/experiments", json={
        "scenario": str(folder / "scenario.yaml"), "definition": str(folder / "experiment.rune"),
        "mode": "fast"}).json()["id"]
    client.post(f"/v1/experiments/{exp}/start")
    deadline = time.monotonic() + 600
    while not testbed.get(exp).over:
        assert time.monotonic() < deadline, "scenario 2 did not end within 600 s"
        time.sleep(0.5)
    run = testbed.get(exp)
    assert run.state == "stopped" and run.why == "every robot arrived", run.why
    goals = {r.id: r.destination for r in load_scenario(folder / "scenario.yaml").robots}
    replay = Replay(run.folder)
    with serving(replay_app(replay, TOKEN)) as base:
        sign_in(chrome, f"{base}/v1/experiments/{replay.experiment}/view", TOKEN)
        last = chrome.execute_script("return runeView.frames") - 1
        chrome.find_element(By.ID, "slider").send_keys(Keys.END)
        wait_js(chrome, f"runeView.frame === {last}")
        robots = {r["id"]: r for r in drawn_colours(chrome)}
        assert set(robots) == set(goals)
        for rid, (gx, gy) in goals.items():
            r = robots[rid]
            assert r["state"] == "arrived", r
            assert math.hypot(r["x"] - gx, r["y"] - gy) < 0.5, (r, (gx, gy))
        assert_no_token_anywhere(chrome)


# -- a replay of several windows ----------------------------------------------------------------
# A synthetic scenario 2 run of 450 steps served in windows of 64 frames: the page fetches only
# the windows it is asked to show (and the next one when it is half-way through one), and at
# every frame it shows, on either side of a window's edge, the robots are where a page that
# applied every frame from the first would have them; playing crosses from one window into the
# next without a stop or an error.
WINDOWS_TOKEN = "browser-windows-token-3"
STEPS = 450
WINDOW = 64


def positions(replay: Replay, p: int) -> dict[str, tuple[float, float]]:
    """Where each robot is at frame ``p`` on a page that applied every frame up to it."""
    page = Decoded(replay.scene_json())
    for f in replay.frames[: p + 1]:
        page.apply(f)
    return {rid: page.robot(rid)[0] for rid in page.ids}


def test_the_page_fetches_the_windows_it_shows_and_agrees_across_their_edges(chrome, tmp_path):
    replay = Replay(write_run(tmp_path / "run", PAIR, steps=STEPS), window=WINDOW)
    assert replay.windows == 8
    with serving(replay_app(replay, WINDOWS_TOKEN)) as base:
        sign_in(chrome, f"{base}/v1/experiments/{replay.experiment}/view", WINDOWS_TOKEN)
        assert chrome.execute_script("return runeView.frames") == STEPS + 1
        for p in (STEPS, 256, 255, 257, 300, 0):
            chrome.execute_script(f"runeView.seek({p})")
            wait_js(chrome, f"runeView.frame === {p}", what=f"frame {p}")
            shown = {r["id"]: (r["x"], r["y"]) for r in
                     chrome.execute_script("return runeView.robots")}
            assert shown == positions(replay, p), p  # both cm / 100
        asked = {int(m.group(1)) for _, url in requests_made(performance_log(chrome))
                 if (m := re.search(r"/view/frames\?window=(\d+)$", url))}
        # 0 first; 450 is in 7; 256 and 257 in 4, 255 at the end of 3 (so 4 after it, held
        # already), 300 past 4's middle (so 5 ahead)
        assert asked == {0, 3, 4, 5, 7}, asked

        speeds = chrome.execute_script(
            "return [...document.getElementById('speed').options].map((o) => o.value)")
        chrome.execute_script(f"document.getElementById('speed').value = "
                              f"'{max(speeds, key=float)}';"
                              "document.getElementById('play').click()")
        wait_js(chrome, f"runeView.frame > {2 * WINDOW + 5}", timeout_s=60,
                what="playing into the third window")
        chrome.execute_script("document.getElementById('play').click()")
        assert chrome.execute_script("return runeView.error") is None
        severe = [e["message"] for e in chrome.get_log("browser") if e["level"] == "SEVERE"]
        assert all("status of 401" in m for m in severe), severe
