"""The replay's page over a run of several windows, in Debian's headless chromium.

A synthetic scenario 2 run of 450 steps served in windows of 64 frames: the page fetches only
the windows it is asked to show (and the next one when it is half-way through one), and at
every frame it shows, on either side of a window's edge, the robots are where a page that
applied every frame from the first would have them; playing crosses from one window into the
next without a stop or an error.
"""

from __future__ import annotations

import os
import re

import pytest
from browser import (
    CHROMEDRIVER,
    CHROMIUM,
    chromium,
    performance_log,
    requests_made,
    serving,
    sign_in,
    wait_js,
)
from view_support import PAIR, Decoded, write_run

from rune_master.control.view_routes import replay_app
from rune_master.view.replay import Replay

pytestmark = [pytest.mark.browser]

TOKEN = "browser-windows-token-3"
STEPS = 450
WINDOW = 64


@pytest.fixture()
def chrome(tmp_path):
    for path in (CHROMIUM, CHROMEDRIVER):
        if not path.exists():
            if os.environ.get("RUNE_ALLOW_SKIP") == "1":
                pytest.skip(f"no {path}")
            pytest.fail(f"no {path}: apt-get install chromium chromium-driver (host/setup.sh "
                        "does; set RUNE_ALLOW_SKIP=1 to skip instead)")
    with chromium(tmp_path / "chromium-profile") as driver:
        yield driver


def positions(replay: Replay, p: int) -> dict[str, tuple[float, float]]:
    """Where each robot is at frame ``p`` on a page that applied every frame up to it."""
    page = Decoded(replay.scene_json())
    for f in replay.frames[: p + 1]:
        page.apply(f)
    return {rid: page.robot(rid)[0] for rid in page.ids}


def test_the_page_fetches_the_windows_it_shows_and_agrees_across_their_edges(chrome, tmp_path):
    replay = Replay(write_run(tmp_path / "run", PAIR, steps=STEPS), window=WINDOW)
    assert replay.windows == 8
    with serving(replay_app(replay, TOKEN)) as base:
        sign_in(chrome, f"{base}/v1/experiments/{replay.experiment}/view", TOKEN)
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
