"""Free-running spaces in real experiments (docs/spaces.md#free-running-spaces): unmodified
programs of the ``free-tools`` image (examples/free-tools) beside the Map Manager, the thesis'
robots, real containers and the real shaper, in real time.

* a space on an ns-2 trace, mixed with a thesis robot: the Map Manager's ground truth is the
  trace's position at every step, and what the program reads through gpsd (NMEA and TPV, by
  gpsd's own client library) and the HTTP endpoint is that ground truth; a space whose program
  exits early is recorded with its exit code and its output;
* ``scenarios/free-iperf3``: iperf3 between two free-running spaces moving apart; each second's
  rate and loss follow the pair's ΔQ within the shaper tests' tolerances;
* ``scenarios/free-mqtt``: robots publish state to a base over MQTT; delivered near, lost far,
  delivered again on the way back; the thesis' robots in the same run arrive, no collision;
* ``scenarios/free-ros2``: the same over ROS 2 (rclpy, Fast DDS) on the per-receiver medium.
"""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import numpy as np
import pytest
from measure import binomial_acceptance

from mapmanager.position import from_geo, parse_nmea_position
from rune_master.run_command import run_scenario

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow]

#: A walk for the trace test: still until 1 s, 8 m east at 1 m/s, then 6 m north at 2 m/s.
WALK = """\
$node_(0) set X_ 0.0
$node_(0) set Y_ 0.0
$node_(0) set Z_ 0.0
$ns_ at 1.0 "$node_(0) setdest 8.0 0.0 1.0"
$ns_ at 9.5 "$node_(0) setdest 8.0 6.0 2.0"
"""
#: Where the walk is at t (by hand, from the lines above: not the testbed's reader).
WALK_POINTS = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (9.0, 8.0, 0.0), (9.5, 8.0, 0.0),
               (12.5, 8.0, 6.0)]

MIXED_SCENARIO = """\
name: free-trace
environment: {preset: indoor}
robot_defaults: {radius: 0.5, max_velocity: 0.5}
step_ms: 250
time_limit_s: 30
mode: realtime
robots:
  - {id: rb01, priority: 1, source: [-12.0, -8.0], destination: [-12.0, 0.0]}
  - id: walker
    free:
      trace: {format: ns2, file: walk.ns2}
      command: [where.py]
      environment: {WHERE_EVERY_S: "0.25"}
  - id: quitter
    source: [20.0, 20.0]
    free: {waypoints: [[20.0, 20.0]], speed: 0.1,
           command: [sh, -c, "echo bye from quitter; sleep 3; exit 7"]}
"""

MIXED_DEFINITION = """\
BGNMODULELIST
MODULE(free_tools.so.*, free, free-tools)
ENDMODULELIST
BGNSPACELIST
SPACE(map_manager, local, map_manager.so.1)
SPACE(rb01, local, robot.so.1)
SPACE(walker, local, free_tools.so.1)
SPACE(quitter, local, free_tools.so.1)
ENDSPACELIST
BGNCONDUITLIST
CONDUIT(rb01, map_manager)
CONDUIT(map_manager, rb01)
CONDUIT(rb01, walker)
CONDUIT(walker, rb01)
ENDCONDUITLIST
"""


def walk_at(t: float) -> tuple[float, float]:
    ts = [p[0] for p in WALK_POINTS]
    return (float(np.interp(t, ts, [p[1] for p in WALK_POINTS])),
            float(np.interp(t, ts, [p[2] for p in WALK_POINTS])))


def _run(folder: Path, results: Path, monkeypatch, repo_root: Path) -> tuple[int, Path]:
    monkeypatch.chdir(repo_root)  # compose/generated is repo-relative
    code = asyncio.run(run_scenario(folder, None, None, results, port=0))
    (out,) = [p for p in results.iterdir() if p.is_dir()]
    return code, out


def _logs(out: Path) -> Path:
    run = json.loads((out / "run.json").read_text())
    return out / "logs" / run["experiment"]


def _output(out: Path, space: str) -> list[str]:
    """A free-running space's program output, the engine's stamps taken off."""
    (path,) = (_logs(out) / space).rglob("output.log")
    return [line.partition(" ")[2] for line in path.read_text().splitlines()]


@pytest.fixture()
def free_tools(docker_client, image_tag) -> str:
    import docker.errors

    ref = f"free-tools:{image_tag}"
    try:
        docker_client.images.get(ref)
    except docker.errors.ImageNotFound:
        pytest.fail(f"image {ref} is missing: run `make images`")
    return ref


def test_a_trace_is_followed_and_read_back_through_gpsd_and_http(
        repo_root, tmp_path, monkeypatch, docker_client, robot_image, free_tools,
        root_user) -> None:
    folder = tmp_path / "free-trace"
    folder.mkdir()
    (folder / "scenario.yaml").write_text(MIXED_SCENARIO)
    (folder / "experiment.rune").write_text(MIXED_DEFINITION)
    (folder / "walk.ns2").write_text(WALK)
    code, out = _run(folder, tmp_path / "results", monkeypatch, repo_root)
    summary = json.loads((out / "summary.json").read_text())
    assert code == 0, summary["why"]
    assert summary["why"] == "every robot arrived"  # rb01, the only one stepped
    assert summary["collisions"] == 0

    # the Map Manager's ground truth: the trace, at every step
    (mm_log,) = (_logs(out) / "map_manager").rglob("map_manager.jsonl")
    truth = [e for e in map(json.loads, mm_log.read_text().splitlines())
             if e.get("event") == "free_at"]
    assert len(truth) >= 40, f"{len(truth)} steps with the walker"
    for e in truth:
        assert e["positions"]["walker"] == pytest.approx(walk_at(e["t"]), abs=1e-3), e["t"]
    places = {tuple(e["positions"]["walker"]) for e in truth}

    # what the program read: NMEA sentences and TPV reports via gpsd's client library, JSON
    # over HTTP; each is a place of the ground truth (NMEA's minutes carry 6 decimals: 2 mm)
    lines = _output(out, "walker")
    nmea = [line.split(" ", 1)[1] for line in lines if line.startswith("nmea $GPRMC")]
    tpv = [line.split()[1:] for line in lines if line.startswith("tpv ")]
    http = [json.loads(line.split(" ", 1)[1]) for line in lines if line.startswith("http {")]
    print(f"\nwalker: {len(truth)} steps; read {len(nmea)} RMC, {len(tpv)} TPV, "
          f"{len(http)} HTTP")
    assert len(nmea) >= 20 and len(tpv) >= 20 and len(http) >= 20

    def near_truth(x: float, y: float, tol: float) -> bool:
        return min(math.dist((x, y), p) for p in places) <= tol

    for sentence in nmea:
        assert near_truth(*from_geo(*parse_nmea_position(sentence)), 0.01), sentence
    for lat, lon in tpv:
        assert near_truth(*from_geo(float(lat), float(lon)), 1e-3), (lat, lon)
    for fix in http:
        assert fix["space"] == "walker"
        assert (fix["x"], fix["y"]) == pytest.approx(walk_at(fix["t"]), abs=1e-3)
    read = {round(from_geo(*parse_nmea_position(s))[0]) for s in nmea}
    assert len(read) >= 6, f"the NMEA positions did not follow the walk: x in {sorted(read)}"

    # the early exit: its code, when, its output; the run went on without it
    run = json.loads((out / "run.json").read_text())
    assert run["spaces_exited"]["quitter"]["exit_code"] == 7
    assert summary["spaces_exited"]["quitter"]["exit_code"] == 7
    assert "bye from quitter" in _output(out, "quitter")
    (exit_file,) = (_logs(out) / "quitter").rglob("exit.json")
    assert json.loads(exit_file.read_text())["exit_code"] == 7
    master = [json.loads(x) for x in (_logs(out) / "master.jsonl").read_text().splitlines()]
    exited = [e for e in master if e.get("event") == "space_exited"]
    assert [e["space"] for e in exited] == ["quitter"] and exited[0]["exit_code"] == 7


def test_iperf3_between_free_running_spaces_follows_the_pairs_delta_q(
        repo_root, tmp_path, monkeypatch, docker_client, robot_image, free_tools,
        root_user) -> None:
    code, out = _run(repo_root / "scenarios" / "free-iperf3", tmp_path, monkeypatch,
                     repo_root)
    summary = json.loads((out / "summary.json").read_text())
    assert code == 0, summary["why"]
    assert (out / "iperf3.png").exists()
    server = summary["programs"]["iperf3"]["rover"]
    assert server["pair"] == ["base", "rover"]
    seconds = server["intervals"][2:]  # the first two: the test's own start (a burst)
    rows = []
    for s in seconds:
        # the rate: the shaper tests' 15 % (and a floor), over the model's rates for the second
        # moved by up to a step's half either way (results.programs.ALIGNMENT_S)
        ok_rate = (0.85 * s["model_rate_lo"] - 50e3 <= s["rate_bps"]
                   <= 1.15 * s["model_rate_hi"] + 50e3)
        ok_loss = True  # the loss: binomial, 99 %, over the same range of the model's
        if s["total"]:
            lo, _ = binomial_acceptance(s["total"], s["model_loss_lo"])
            _, hi = binomial_acceptance(s["total"], s["model_loss_hi"])
            ok_loss = lo <= s["lost"] <= hi
        rows.append((s, ok_rate and ok_loss))
    print(f"\niperf3: {len(seconds)} seconds")
    for s, ok in rows:
        print(f"  {s['rate_bps'] / 1e6:6.3f} Mbit/s (model {s['model_rate_lo'] / 1e6:6.3f}.."
              f"{s['model_rate_hi'] / 1e6:6.3f}, bandwidth {s['model_bandwidth_bps'] / 1e6:6.3f})"
              f" lost {s['lost']}/{s['total']} (model {s['model_loss_lo']:.3f}.."
              f"{s['model_loss_hi']:.3f}) {'ok' if ok else 'OFF'}")
    assert len(seconds) >= 40
    # a second after a dip may carry what the shaper's queue held back: a few are let off,
    # and the whole test's bytes must still be the model's
    bad = [s for s, ok in rows if not ok]
    assert len(bad) <= len(rows) // 20 + 1, f"{len(bad)} of {len(rows)} seconds off the model"
    got, want = sum(s["rate_bps"] for s in seconds), sum(s["model_rate_bps"] for s in seconds)
    assert abs(got - want) <= 0.05 * want, f"{got / 8e6:.1f} MB received, model {want / 8e6:.1f}"
    # the run covered what the model does as the two part: all that is offered gets through,
    # the bandwidth caps it (the loss still low), and the link is gone
    assert any(s["model_bandwidth_lo"] > 1.4 * s["offered_bps"] for s in seconds)
    assert sum(s["model_rate_hi"] < 0.8 * s["offered_bps"] and s["model_loss_hi"] < 0.2
               for s in seconds) >= 5
    assert sum(s["model_rate_hi"] < 50e3 for s in seconds) >= 5


def _delivered_near_lost_far_and_again_on_the_way_back(out: Path, publishers: list[str],
                                                       turned_s: float) -> None:
    """The state examples' one shape of result: near the base every message arrives, past the
    range none, and on the way back they arrive again (a TCP client reconnected, or DDS
    rediscovered its peer)."""
    sent = json.loads((out / "summary.json").read_text())["programs"]["delivery"]
    assert sent["base"] == "base" and sorted(sent["publishers"]) == publishers
    assert (out / "delivery.png").exists()
    for space, v in sent["publishers"].items():
        bins = v["by_distance"]
        near = [b for b in bins if b["to_m"] <= 10]
        far = [b for b in bins if b["from_m"] >= 24]
        sent_near, got_near = sum(b["sent"] for b in near), sum(b["delivered"] for b in near)
        sent_far, got_far = sum(b["sent"] for b in far), sum(b["delivered"] for b in far)
        print(f"\n{space}: {v['delivered']}/{v['sent']} delivered; within 10 m "
              f"{got_near}/{sent_near}, beyond 24 m {got_far}/{sent_far}")
        assert sent_near >= 10 and got_near >= 0.85 * sent_near  # the first may go unheard
        assert sent_far >= 5 and got_far <= 0.1 * sent_far
    last = {}
    for line in _output(out, "base"):
        topic, _, payload = line.partition(" ")
        if topic.startswith("robots/"):
            last[topic] = json.loads(payload)
    for space in publishers:
        back = last[f"robots/{space}"]
        assert back["t"] > turned_s + 10 and math.hypot(back["x"], back["y"]) < 18, \
            f"{space}: nothing delivered on the way back ({back})"


def test_mqtt_state_reaches_the_base_by_distance_in_a_mixed_experiment(
        repo_root, tmp_path, monkeypatch, docker_client, robot_image, free_tools,
        root_user) -> None:
    code, out = _run(repo_root / "scenarios" / "free-mqtt", tmp_path, monkeypatch, repo_root)
    summary = json.loads((out / "summary.json").read_text())
    assert code == 0, summary["why"]
    thesis = [r for r in summary["robots"] if not r["free"]]
    assert [r["id"] for r in thesis] == ["rb01", "rb02"] and all(r["arrived"] for r in thesis)
    assert summary["collisions"] == 0
    _delivered_near_lost_far_and_again_on_the_way_back(
        out, ["pub1", "pub2", "pub3"], turned_s=3.0 + 25.0 / 1.2)  # 28 m out, then back


def test_ros2_nodes_find_each_other_over_the_medium_and_deliver_by_distance(
        repo_root, tmp_path, monkeypatch, docker_client, robot_image, image_tag,
        root_user) -> None:
    """rclpy on Fast DDS, ROS 2's wheels from the package index (examples/ros2): discovery is
    multicast, which the per-receiver medium carries to each receiver with its pair's ΔQ."""
    import docker.errors

    try:
        docker_client.images.get(f"ros2-tools:{image_tag}")
    except docker.errors.ImageNotFound:
        pytest.fail(f"image ros2-tools:{image_tag} is missing: run `make images`")
    code, out = _run(repo_root / "scenarios" / "free-ros2", tmp_path, monkeypatch, repo_root)
    summary = json.loads((out / "summary.json").read_text())
    assert code == 0, summary["why"]
    assert json.loads((out / "run.json").read_text())["shaper_backend"] == "medium"
    _delivered_near_lost_far_and_again_on_the_way_back(
        out, ["ros1", "ros2"], turned_s=8.0 + 25.0 / 1.2)  # 28 m out, then back
