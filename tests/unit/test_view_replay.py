"""``rune view``: the frames of a finished run, from a results folder alone, and its server."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from view_support import PAIR, Decoded, write_run

from rune_master.control.auth import COOKIE
from rune_master.control.view_routes import CSP, replay_app
from rune_master.results import ResultsError
from rune_master.view.replay import Replay

TOKEN = "replay-token-42"


def decoded(replay: Replay, upto: int | None = None) -> Decoded:
    page = Decoded(replay.scene_json())
    for f in replay.frames[: None if upto is None else upto + 1]:
        page.apply(f)
    return page


def test_the_last_frame_has_both_robots_at_their_destinations_and_arrived(tmp_path):
    folder = write_run(tmp_path / "run", PAIR, pause_after=10)
    replay = Replay(folder)
    assert replay.experiment == "eview0001" and replay.steps == len(replay.frames) - 1
    assert replay.frames[0]["f"] == "full" and replay.frames[0]["watch_pair"] == ["rb01", "rb02"]
    end = decoded(replay)
    assert end.robot("rb01") == ((20.0, -20.0), "a") and end.robot("rb02") == ((-20.0, 20.0), "a")
    start = decoded(replay, 1)
    assert start.robot("rb01") == ((-20.0, 20.0), "m") and start.step == 0
    # the facts of each step: overruns counted, the pause, the real-time factor of the wall times
    assert decoded(replay, 5).info["overruns"] == 1
    assert decoded(replay, 11).info["paused"] is True
    assert decoded(replay, 12).info["paused"] is False
    assert replay.frames[20]["rtf"] == pytest.approx(1.0)


def test_links_come_from_the_runs_own_wlan_model_on_the_logged_positions(tmp_path):
    replay = Replay(write_run(tmp_path / "run", PAIR))
    # 56.6 m apart at first (indoor reaches about 18 m), then they meet in the middle
    assert decoded(replay, 1).link("rb01", "rb02") is None
    middle = len(replay.frames) // 2
    assert decoded(replay, middle).link("rb01", "rb02") == 0.0
    without = Replay(write_run(tmp_path / "again", PAIR), links=False)
    assert decoded(without, middle).link("rb01", "rb02") is None


def test_a_robot_out_of_the_run_is_failed_from_its_step_and_faults_are_listed(tmp_path):
    folder = write_run(tmp_path / "run", PAIR, out={"rb02": 8})
    master = folder / "logs" / "eview0001" / "master.jsonl"
    lines = master.read_text().splitlines(True)
    at = next(i for i, line in enumerate(lines) if '"step": 8,' in line)
    fault = ('{"event": "fault", "fault": "1", "outcome": "applied", "step": 8, "kind": "kill", '
             '"description": "kill 1 at random", "targets": ["rb02"]}\n')
    master.write_text("".join([*lines[:at], fault, *lines[at:]]))
    replay = Replay(folder)
    assert decoded(replay, 8).robot("rb02")[1] == "m"
    late = decoded(replay, 9)
    assert late.robot("rb02")[1] == "f" and late.info["faults"] == ["1: kill 1 at random (rb02)"]
    assert decoded(replay).robot("rb02")[1] == "f"


def test_a_folder_without_its_logs_is_an_error_naming_the_file(tmp_path):
    folder = write_run(tmp_path / "run", PAIR)
    (folder / "logs" / "eview0001" / "master.jsonl").unlink()
    with pytest.raises(ResultsError, match=r"master\.jsonl"):
        Replay(folder)


def test_the_replay_server_is_closed_without_the_token_and_serves_the_frames_with_it(tmp_path):
    replay = Replay(write_run(tmp_path / "run", PAIR))
    client = TestClient(replay_app(replay, TOKEN), follow_redirects=False)
    page = "/v1/experiments/eview0001/view"
    r = client.get(page)
    assert r.status_code == 401 and 'action="/v1/signin"' in r.text
    assert r.headers["content-security-policy"] == CSP
    assert client.get(f"{page}/frames").status_code == 401
    assert client.get("/v1/experiments").status_code == 401
    signed = client.post("/v1/signin", data={"token": TOKEN, "next": page})
    assert signed.status_code == 303 and signed.headers["location"] == page
    client.cookies.set(COOKIE, TOKEN)
    got = client.get(page)
    assert got.status_code == 200 and 'data-page="view"' in got.text and TOKEN not in got.text
    scene = client.get(f"{page}/scene").json()
    assert scene["mode"] == "replay" and scene["steps"] == replay.steps
    frames = client.get(f"{page}/frames", headers={"Accept-Encoding": "gzip"})
    assert frames.headers.get("content-encoding") == "gzip"
    assert frames.json()["frames"] == replay.frames
    assert client.get("/v1/experiments").json()[0]["id"] == "eview0001"
    assert client.get("/v1/experiments/other/view").status_code == 404
    assert client.get("/v1/experiments/other/view/frames").status_code == 404
