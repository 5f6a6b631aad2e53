"""``rune view`` of a long run: start-up reads the master's and the Map Manager's logs once and
keeps O(steps / 64) offsets, a window of frames from the run's end is made from its own lines
(the robots' logs bisected by step), in bounded time and memory.

The run: :data:`STEPS` steps of scenario 2's pair (:func:`view_support.write_long_run`, about
63 MB of logs at 100,000 steps). The bounds are CPU time (the machine is shared; another
process's load does not count) and traced Python memory (numpy's arrays included), with a wide
margin over what this machine measures: start-up 8 µs a step, 0.8 MB at its peak; a window of
512 frames 0.4–0.7 s, 1.6 MB (``python tests/bench/bench_replay.py`` measures 1,000,000).
"""

from __future__ import annotations

import json
import time
import tracemalloc

import pytest
from fastapi.testclient import TestClient
from view_support import write_long_run

from rune_master.control.view_routes import replay_app
from rune_master.view.replay import Replay

STEPS = 100_000
START_CPU_S_PER_STEP = 25e-6
START_PEAK_BYTES = 4 << 20
WINDOW_CPU_S = 2.0
WINDOW_PEAK_BYTES = 16 << 20
TOKEN = "long-token-7"


@pytest.fixture(scope="module")
def long_run(tmp_path_factory):
    return write_long_run(tmp_path_factory.mktemp("long") / "run", STEPS)


def strict(body: bytes) -> dict:
    def refuse(name: str) -> None:
        raise ValueError(name)

    return json.loads(body, parse_constant=refuse)


def test_start_up_reads_the_logs_once_in_bounded_time_and_memory(long_run):
    size = sum(p.stat().st_size for p in long_run.rglob("*.jsonl"))
    cpu = time.process_time()
    wall = time.perf_counter()
    replay = Replay(long_run)
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    print(f"\nrune view start-up, {STEPS:,} steps ({size / 1e6:.0f} MB of logs): "
          f"{cpu:.2f} s CPU, {wall:.2f} s wall, {replay.windows} windows of {replay.window}")
    assert replay.steps == STEPS and replay.windows == (STEPS + replay.window) // replay.window
    assert cpu < START_CPU_S_PER_STEP * STEPS
    tracemalloc.start()
    try:
        again = Replay(long_run)
        kept, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    print(f"start-up memory: peak {peak / 1e6:.2f} MB, kept {kept / 1e6:.2f} MB")
    assert peak < START_PEAK_BYTES and peak < size / 10
    assert again.status()["step"] == STEPS - 1 and again.master.overruns[-1] == STEPS - 1


def test_a_frame_from_the_end_is_served_quickly_from_its_own_window(long_run):
    replay = Replay(long_run)
    client = TestClient(replay_app(replay, TOKEN), headers={"Authorization": f"Bearer {TOKEN}"})
    last = replay.windows - 1
    tracemalloc.start()
    cpu, wall = time.process_time(), time.perf_counter()
    try:
        r = client.get(f"/v1/experiments/{replay.experiment}/view/frames",
                       params={"window": last})
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    print(f"\nthe last window ({replay.window} frames): {cpu:.2f} s CPU, {wall:.2f} s wall, "
          f"peak {peak / 1e6:.2f} MB")
    assert r.status_code == 200
    frames = strict(r.content)["frames"]
    assert frames[0]["f"] == "full" and frames[-1]["k"] == STEPS - 1
    assert len(frames[0]["tr"][0]) == 2 * 40  # the trail reaches back into the window before
    assert cpu < WINDOW_CPU_S and peak < WINDOW_PEAK_BYTES
    # the same frames as a page that applied every frame before would see (one window apart)
    assert replay.frames[STEPS] == frames[-1]


def test_windows_agree_with_each_other_where_they_meet(long_run):
    """A window's first frame (full) is what the window before it ends at, applied on: the
    positions, states and info, whichever window made them (the links come from the same
    draws; ARF's rate state starts anew, so a level may differ by the model's rate steps)."""
    from view_support import Decoded

    replay = Replay(long_run, window=100)
    w = 700  # frames 70,000 … 70,099
    page = Decoded(replay.scene_json())
    page.apply(strict(replay.window_json(w - 1))["frames"][0])
    for f in strict(replay.window_json(w - 1))["frames"][1:]:
        page.apply(f)
    page.apply(replay.frames[w * 100])  # the next step as a delta
    head = Decoded(replay.scene_json())
    head.apply(strict(replay.window_json(w))["frames"][0])
    assert head.xy == page.xy and head.st == page.st and head.step == page.step == w * 100 - 1
    assert head.info == page.info and head.info["overruns"] == 70
