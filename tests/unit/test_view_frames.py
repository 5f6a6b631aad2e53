"""The live view's frames: quantisation, deltas that rebuild the full frame, and their size.

The 100-robot world is scenario 5's scale: 100 robots on a grid, the outdoor WLAN model, a few
thousand connected pairs, every robot moving each step. Its bytes per step and the cost of one
``LiveView.observe`` (the step engine's share) are printed (``pytest -s``).
"""

from __future__ import annotations

import asyncio
import itertools
import json
import statistics

import numpy as np
import pytest
from view_support import (
    THREE,
    Decoded,
    PlannedReport,
    grid_scenario,
    moving_world,
    scenario_of,
)

from channel.deltaq import DeltaQMatrix
from rune_master.view.frames import (
    ARRIVED,
    FAILED,
    MOVING,
    NO_POS,
    WAITING,
    LinkOrder,
    Scene,
    Snapshot,
    cm,
    delta_frame,
    encode,
    full_frame,
    positions_of,
    states_of,
)
from rune_master.view.live import QUEUE_FRAMES, LiveView
from runespace.protocol import WorldReport


def matrix(nodes, loss, linked) -> DeltaQMatrix:
    n = len(nodes)
    z = np.zeros((n, n))
    return DeltaQMatrix(tuple(nodes), np.asarray(loss, float), z, z, z + 1e6,
                        np.asarray(linked, bool))


def test_the_scene_holds_every_shape_and_the_field_round_everything():
    scene = Scene.of(scenario_of(THREE))
    doc = json.loads(json.dumps(scene.to_json("live")))
    kinds = {o["id"]: o for o in doc["obstacles"]}
    assert kinds["disc"]["kind"] == "circle" and kinds["disc"]["moving"] == 0
    assert kinds["desk"] | {"width": 2.0, "height": 1.0, "angle_deg": 30.0} == kinds["desk"]
    assert kinds["wall"]["points"][0] == [-5.0, -5.0] and kinds["wall"]["moving"] is None
    x0, y0, x1, y1 = doc["bounds"]
    assert x0 <= -7 and y0 <= -7 and x1 >= 32 and y1 >= 23  # robots, polygon, the disc's path
    assert [r["id"] for r in doc["robots"]] == ["rb01", "rb02", "rb03"]
    # the moving obstacle, in centimetres, where runespace.motion says it is
    assert scene.obstacle_xy(0.0).tolist() == [[1000, 2000]]
    assert scene.obstacle_xy(4.0).tolist() == [[1400, 2000]]


def test_positions_are_whole_centimetres_and_a_robot_left_out_keeps_its_place():
    scene = Scene.of(scenario_of(THREE))
    assert cm(np.array([[1.234, -0.005], [np.nan, 2.0]])).tolist() == [[123, 0], [NO_POS, 200]]
    prev = scene.initial().xy
    xy = positions_of(scene, {"rb01": (1.004, 2.006), "rb09": (5.0, 5.0)}, prev)
    assert xy.tolist() == [[100, 201], [0, 500], [0, 1000]]


def test_states_failed_before_arrived_before_moving_or_waiting():
    scene = Scene.of(scenario_of(THREE))
    prev = np.array([MOVING, MOVING, MOVING], np.uint8)
    state = states_of(scene, {"rb01": (0.5, 0.0), "rb02": (0.0, 0.001)}, ["rb03"], [], prev)
    assert state.tolist() == [MOVING, WAITING, ARRIVED]
    state = states_of(scene, {"rb01": (0.5, 0.0)}, ["rb01"], ["rb01"], state)
    assert state.tolist() == [FAILED, WAITING, ARRIVED]


def test_a_pair_is_linked_either_way_and_carries_the_worse_loss_in_5_percent_levels():
    scene = Scene.of(scenario_of(THREE))
    # the matrix names the robots in another order than the scene: rb03, rb01, rb02
    nodes = ("rb03", "rb01", "rb02")
    loss = [[0, 0.30, 0], [0.10, 0, 0.021], [0, 0.0, 0]]
    linked = [[0, 1, 0], [1, 0, 1], [0, 0, 0]]  # rb01 → rb02 only: one way
    levels = LinkOrder(scene).levels(matrix(nodes, loss, linked))
    assert levels[0, 2] == 6  # rb01 ↔ rb03: 30 % the worse way
    assert levels[0, 1] == 20  # rb01 → rb02 linked, rb02 → rb01 not: 100 % one way
    assert levels[1, 2] == -1 and (levels[np.tril_indices(3)] == -1).all()
    # a robot the matrix lacks has no link
    levels = LinkOrder(scene).levels(matrix(("rb01", "rb02"), [[0, 0], [0, 0]], [[0, 1], [1, 0]]))
    assert levels[0, 1] == 0 and (levels[:, 2] == -1).all()


def snapshot(step, xy, state, links, ob=((0, 0),)) -> Snapshot:
    return Snapshot(step, step * 0.25, np.asarray(xy, np.int32), np.asarray(state, np.uint8),
                    np.asarray(links, np.int8), np.asarray(ob, np.int32))


def test_a_delta_holds_only_what_changed():
    none = [[-1, -1, -1]] * 3
    a = snapshot(0, [[0, 0], [100, 0], [200, 0]], [0, 0, 0], none)
    links = [[-1, 0, 4], [-1, -1, -1], [-1, -1, -1]]
    b = snapshot(1, [[0, 0], [112, 0], [200, 0]], [0, 2, 0], links, ob=((5, 0),))
    d = delta_frame(a, b)
    assert d == {"f": "d", "k": 1, "t": 0.25, "rtf": None, "mv": [1, 112, 0], "st": [1, "a"],
                 "ob": [0, 5, 0], "la": {"0": [1], "4": [2]}}
    c = snapshot(2, [[0, 0], [112, 0], [200, 0]], [0, 2, 0],
                 [[-1, 0, -1], [-1, -1, 20], [-1, -1, -1]], ob=((5, 0),))
    assert delta_frame(b, c) == {"f": "d", "k": 2, "t": 0.5, "rtf": None,
                                 "la": {"20": [5]}, "lr": [2]}
    assert delta_frame(c, c) == {"f": "d", "k": 2, "t": 0.5, "rtf": None}
    assert encode(delta_frame(c, c)) == b'{"f":"d","k":2,"t":0.5,"rtf":null}'


def test_a_full_frame_then_deltas_rebuild_every_step():
    rng = np.random.default_rng(7)
    n = 12
    scene = {"robots": [{"id": f"r{i}"} for i in range(n)]}
    snaps = []
    xy = rng.integers(-5000, 5000, (n, 2))
    for k in range(30):
        xy = xy + rng.integers(-1, 2, (n, 2)) * (rng.random((n, 1)) < 0.5)
        links = np.where(rng.random((n, n)) < 0.4, rng.integers(0, 21, (n, n)), -1)
        links[np.tril_indices(n)] = -1
        shown = xy.copy()
        shown[k % n] = NO_POS if k % 7 == 0 else shown[k % n]
        snaps.append(snapshot(k, shown, rng.integers(0, 4, n), links,
                              ob=rng.integers(0, 9, (2, 2))))
    page = Decoded(scene)
    page.apply(json.loads(encode(full_frame(snaps[0]))))
    for prev, cur in itertools.pairwise(snaps):
        page.apply(json.loads(encode(delta_frame(prev, cur))))
        whole = Decoded(scene)
        whole.apply(json.loads(encode(full_frame(cur))))
        assert (page.xy, page.st, page.links, page.ob, page.step) == \
            (whole.xy, whole.st, whole.links, whole.ob, whole.step)


# -- the live source --------------------------------------------------------------------------
def test_observe_builds_the_step_and_a_new_page_gets_trails_and_the_pairs_history():
    scenario = scenario_of(THREE)
    view = LiveView(scenario, trail_steps=4, history_steps=3)
    assert view.full()["k"] == -1 and view.full()["st"] == "www"  # before any step
    steps = moving_world(scenario, 6)
    for k, (world, dq) in enumerate(steps):
        view.observe(k, k * 0.25, world, dq, out=["rb03"] if k >= 4 else [])
    full = view.full()
    assert full["k"] == 5 and full["st"] == "mmf"
    assert [len(t) for t in full["tr"]] == [8, 8, 8]  # the last 4 positions, x and y each
    assert full["tr"][0][-2:] == full["xy"][0:2]
    pair = view.pair("rb01", "rb02")
    assert pair["steps"] == [3, 4, 5] and len(pair["ab"]["loss"]) == 3
    assert pair["ab"]["delay_ms"][-1] == pytest.approx(steps[5][1].delta_q("rb01", "rb02")
                                                       .delay_ms, rel=1e-3)
    with pytest.raises(KeyError):
        view.pair("rb01", "nobody")


def test_a_page_that_falls_behind_gets_a_full_frame_not_a_backlog():
    scenario = scenario_of(THREE)
    view = LiveView(scenario)
    steps = moving_world(scenario, QUEUE_FRAMES + 5)

    async def go() -> list[dict]:
        sub = view.subscribe()
        got = [json.loads(await sub.next(0.1))]  # the full frame, first
        view.observe(0, 0.0, *steps[0])
        got.append(json.loads(await sub.next(0.1)))
        for k, (world, dq) in enumerate(steps[1:], 1):  # the page does not read meanwhile
            view.observe(k, k * 0.25, world, dq)
        got.append(json.loads(await sub.next(0.1)))
        got.append(await sub.next(0.05))
        sub.close()
        return got

    full, first, caught_up, nothing = asyncio.run(go())
    assert full["f"] == "full" and first["f"] == "d" and first["k"] == 0
    assert caught_up["f"] == "full" and caught_up["k"] == QUEUE_FRAMES + 4
    assert nothing is None and not view.subscribers


def test_bytes_per_step_at_100_robots_and_thousands_of_connected_pairs():
    scenario = scenario_of(grid_scenario(100, spacing=8.5))
    steps = moving_world(scenario, 41)
    pairs = [int(np.triu(dq.linked | dq.linked.T, 1).sum()) for _, dq in steps]
    assert statistics.mean(pairs) > 3500
    view = LiveView(scenario)
    view.subscribe()  # a page watching: every step is encoded
    sizes, costs = [], []
    for k, (world, dq) in enumerate(steps):
        view.observe(k, k * 0.25, world, dq)
        if k:
            sizes.append(view.last_frame_bytes)
            costs.append(view.observe_ms)
    full = len(encode(view.full()))
    print(f"\nview frames, 100 robots, {statistics.mean(pairs):.0f} connected pairs "
          f"({int(steps[-1][1].linked.sum())} ordered): delta mean {statistics.mean(sizes):.0f} "
          f"B/step (max {max(sizes)}), full frame {full} B; observe median "
          f"{statistics.median(costs):.2f} ms (max {max(costs):.2f})")
    # every robot moves every step (100 × about 12 bytes), the links at the edge of range come
    # and go with the shadowing draw: a few kB a step, far from a full frame
    assert statistics.mean(sizes) < 12_000 < full


def test_planned_trajectories_are_drawn_once_the_report_carries_the_changed_ones():
    scenario = scenario_of(THREE)
    view = LiveView(scenario)
    here = {"rb01": (0.0, 0.0), "rb02": (0.0, 5.0), "rb03": (0.0, 10.0)}
    view.observe(0, 0.0, PlannedReport(here, plans={
        "rb01": [[0.0, 0.0, 0.0], [4.0, 2.0, 0.0], [60.0, 30.0, 0.0]]}), None)
    first = view.current
    assert first.plans == {0: (0, 0, 0, 400, 200, 0, 6000, 3000, 0)}
    view.observe(1, 0.25, PlannedReport(here), None)  # nothing changed: the same plans
    assert view.current.plans is first.plans
    assert "pl" not in delta_frame(first, view.current)
    view.observe(2, 0.5, PlannedReport(here, plans={"rb01": [], "rb02": [[0.5, 0, 5],
                                                                          [9, 3, 5]]}), None)
    d = delta_frame(first, view.current)
    assert d["pl"] == {"0": [], "1": [50, 0, 500, 900, 300, 500]}
    assert view.full()["pl"] == {"1": [50, 0, 500, 900, 300, 500]}
    # a report without the field (today's WorldReport) leaves them as they are
    view.observe(3, 0.75, WorldReport(positions=here), None)
    assert view.current.plans == {1: (50, 0, 500, 900, 300, 500)}


def _dense_levels(scene: Scene, m: DeltaQMatrix, present) -> np.ndarray:
    """The levels as the view drew them from the n² arrays before it read the links only."""
    from rune_master.view.frames import loss_levels

    n = scene.n
    at = {name: i for i, name in enumerate(m.nodes)}
    take = np.array([at.get(r, -1) for r in scene.robots])
    ok = take >= 0
    linked, loss = np.zeros((n, n), dtype=bool), np.ones((n, n))
    sub = np.ix_(np.nonzero(ok)[0], np.nonzero(ok)[0])
    linked[sub] = m.linked[np.ix_(take[ok], take[ok])]
    loss[sub] = m.loss[np.ix_(take[ok], take[ok])]
    one_way = np.where(linked, loss, 1.0)
    out = loss_levels(np.maximum(one_way, one_way.T))
    out[~((linked | linked.T) & np.triu(np.ones((n, n), dtype=bool), 1))] = -1
    if present is not None and len(present) < n:
        gone = np.array([r not in present for r in scene.robots])
        out[gone, :] = -1
        out[:, gone] = -1
    return out


def test_levels_from_the_links_are_those_of_the_whole_matrix():
    scene = Scene.of(scenario_of(THREE))
    rng = np.random.default_rng(7)
    robots = list(scene.robots)
    for trial in range(60):
        nodes = list(rng.permutation([*robots, "stranger"]))[: len(robots) + trial % 2]
        n = len(nodes)
        linked = rng.random((n, n)) < 0.5
        np.fill_diagonal(linked, False)
        loss = rng.random((n, n))
        m = matrix(nodes, loss, linked)
        present = set(robots[1:]) if trial % 3 == 0 else None
        got = LinkOrder(scene).levels(m, present)
        assert np.array_equal(got, _dense_levels(scene, m, present)), trial
