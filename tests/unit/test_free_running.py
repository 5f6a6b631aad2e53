"""Free-running spaces (docs/spaces.md#free-running-spaces): their mobility read from
waypoints and traces, the scenario and definition checks, and the Map Manager's world and
position service moving and telling them."""

from __future__ import annotations

import dataclasses
import datetime as dt
import gzip
import json
import math
import socket
import urllib.error
import urllib.request

import numpy as np
import pytest

from mapmanager.position import (
    Fix,
    PositionService,
    WorldFixes,
    from_geo,
    nmea_sentences,
    parse_nmea_position,
    to_geo,
)
from mapmanager.world import World
from rune_master.definitions import DefinitionError, parse_definition
from rune_master.definitions.experiment import cross_check
from rune_master.definitions.mobility import parse_bonnmotion, parse_ns2
from rune_master.definitions.scenario import load_scenario, parse_scenario

NS2 = """\
# nodes: 2, pause: 0.0, max speed: 2.0
$node_(0) set X_ 10.0
$node_(0) set Y_ 0.0
$node_(0) set Z_ 0.0
$node_(1) set X_ 0.0
$node_(1) set Y_ 5.0
$god_ set-dist 0 1 1
$ns_ at 1.0 "$node_(0) setdest 20.0 0.0 2.0"
$ns_ at 3.0 "$node_(0) setdest 14.0 3.0 1.0"
$ns_ at 0.5 "$god_ set-dist 0 1 2"
$ns_ at 2.0 "$node_(1) setdest 0.0 9.0 0.5"
"""


def at(w, t):
    ts = [p[0] for p in w]
    return float(np.interp(t, ts, [p[1] for p in w])), float(np.interp(t, ts, [p[2] for p in w]))


def test_ns2_setdest_follows_and_is_interrupted() -> None:
    nodes = parse_ns2(NS2)
    w = nodes[0]
    assert at(w, 0.9) == (10.0, 0.0)  # stands until its first setdest
    assert at(w, 2.0) == pytest.approx((12.0, 0.0))  # 2 m/s from t = 1
    # at t = 3 (14, 0), heading for (14, 3) at 1 m/s: the first setdest never ends
    assert at(w, 3.0) == pytest.approx((14.0, 0.0))
    assert at(w, 4.5) == pytest.approx((14.0, 1.5))
    assert at(w, 100.0) == pytest.approx((14.0, 3.0))
    assert at(nodes[1], 2.0 + 8.0) == pytest.approx((0.0, 9.0))


@pytest.mark.parametrize(("text", "line", "says"), [
    ('$node_(0) set X_ 1\n$node_(0) set Y_ 1\n$ns_ at 1 "$node_(0) setdest 1 1"\n', 3,
     "not an ns-2 movement line"),
    ('$node_(0) set X_ 1\n$node_(0) set Y_ 1\n\n$ns_ at 1 "$node_(3) setdest 1 1 1"\n', 4,
     "node 3 moves before it has a start"),
    ("$node_(0) set X_ one\n", 1, "not an ns-2 movement line"),
])
def test_ns2_bad_line_is_file_line(text: str, line: int, says: str) -> None:
    with pytest.raises(DefinitionError) as err:
        parse_ns2(text, "walk.ns2")
    assert str(err.value).startswith(f"walk.ns2:{line}:1: ")
    assert says in str(err.value)


def test_bonnmotion_lines_are_nodes() -> None:
    nodes = parse_bonnmotion("0 1 2 10 11 2\n\n5 0 0 6 0 3 9 0 3\n")
    assert nodes[0] == [(0.0, 1.0, 2.0), (10.0, 11.0, 2.0)]
    assert nodes[1][0] == (0.0, 0.0, 0.0)  # stands where it first is until its first time
    with pytest.raises(DefinitionError, match=r"^m.movements:2:1: 4 numbers"):
        parse_bonnmotion("0 1 2\n0 1 2 3\n", "m.movements")
    with pytest.raises(DefinitionError, match=r"^m.movements:1:1: time goes back"):
        parse_bonnmotion("5 1 2 4 1 2\n", "m.movements")
    with pytest.raises(DefinitionError, match=r"^m.movements:1:1: not a number: 'x'"):
        parse_bonnmotion("0 1 x\n", "m.movements")


SCENARIO = """\
environment: {preset: indoor}
robots:
  - {id: rb01, priority: 5, source: [-15, -15], destination: [15, -15]}
  - id: walker
    free: {trace: {file: walk.ns2, format: ns2, node: 0, offset: [1, 1]}}
  - id: roamer
    free: {trace: {file: walk.movements.gz, format: bonnmotion, node: 1}}
  - id: cart
    source: [0, 8]
    free: {waypoints: [[4, 8], [4, 12, 2.0]], speed: 1.0, start_s: 2, command: [sleep, "9"],
           environment: {MODE: test}}
  - id: pilot
    source: [-8, 8]
    max_velocity: 0.8
    free: {steered: true}
"""


def write_scenario(tmp_path, text=SCENARIO):
    (tmp_path / "walk.ns2").write_text(NS2)
    with gzip.open(tmp_path / "walk.movements.gz", "wt") as fh:
        fh.write("0 0 0 1 1 0\n0 -10 0 10 0 0\n")
    (tmp_path / "scenario.yaml").write_text(text)
    return tmp_path / "scenario.yaml"


def test_scenario_resolves_free_robots(tmp_path) -> None:
    s = load_scenario(write_scenario(tmp_path))
    walker, roamer, cart, pilot = (s.robot(r) for r in ("walker", "roamer", "cart", "pilot"))
    assert s.free_ids == ("walker", "roamer", "cart", "pilot")
    assert walker.source == (11.0, 1.0) and walker.destination == (15.0, 4.0)
    assert walker.max_velocity == pytest.approx(2.0)  # the trace's own top speed
    assert roamer.free.trajectory == ((0.0, -10.0, 0.0), (10.0, 0.0, 0.0))
    assert cart.free.trajectory == ((0.0, 0.0, 8.0), (2.0, 0.0, 8.0), (6.0, 4.0, 8.0),
                                    (8.0, 4.0, 12.0))
    assert cart.free.command == ("sleep", "9") and cart.free.environment == (("MODE", "test"),)
    assert pilot.free.steered and pilot.free.trajectory == ((0.0, -8.0, 8.0),)
    assert pilot.max_velocity == 0.8
    # priorities: the free ones above every given one, all different
    assert sorted(r.priority for r in s.robots) == [5, 6, 7, 8, 9]
    from runespace.scenario import Scenario

    assert Scenario.from_json(json.loads(json.dumps(s.to_json()))).robots == s.robots


@pytest.mark.parametrize(("robot", "says"), [
    ("{id: f, free: {trace: {file: ../walk.ns2, format: ns2}}}", "must be in the scenario"),
    ("{id: f, free: {trace: {file: /etc/passwd, format: ns2}}}", "must be in the scenario"),
    ("{id: f, free: {trace: {file: walk.ns2, format: ns2, node: 7}}}", "no node 7"),
    ("{id: f, source: [0, 0], free: {waypoints: [[1, 1]]}}", "waypoints[0] has no speed"),
    ("{id: f, free: {waypoints: [[1, 1]], speed: 1}}", "source is required"),
    ("{id: f, source: [0, 0], free: {steered: true, waypoints: [[1, 1]], speed: 1}}",
     "moves one way"),
    ("{id: f, source: [0, 0]}", "robots[0].priority: Field required"),
])
def test_bad_free_robot_names_the_line(tmp_path, robot: str, says: str) -> None:
    sub = tmp_path / "s"
    sub.mkdir()
    (tmp_path / "walk.ns2").write_text(NS2)  # beside the folder: out of bounds
    path = write_scenario(sub, f"environment: {{preset: indoor}}\nrobots:\n  - {robot}\n")
    with pytest.raises(DefinitionError) as err:
        load_scenario(path)
    assert says in str(err.value)
    assert f"{path}:3:" in str(err.value) or "walk.ns2:" in str(err.value)


def test_trace_file_over_the_api_is_refused_inline_is_read() -> None:
    text = ("environment: {preset: indoor}\nrobots:\n"
            "  - {id: f, free: {trace: {file: walk.ns2, format: ns2}}}\n")
    with pytest.raises(DefinitionError, match="only beside a scenario file"):
        parse_scenario(text, "<scenario_text>")
    inline = ("environment: {preset: indoor}\nrobots:\n"
              f"  - {{id: f, free: {{trace: {{text: {json.dumps(NS2)}, format: ns2}}}}}}\n")
    assert parse_scenario(inline, "<scenario_text>").robot("f").destination == (14.0, 3.0)


DEFINITION = """\
BGNMODULELIST
MODULE(tools.so.*, free, free-tools)
ENDMODULELIST
BGNSPACELIST
SPACE(map_manager, local, map_manager.so.1)
SPACE(rb01, local, robot.so.1)
SPACE(walker, local, tools.so.1)
ENDSPACELIST
BGNCONDUITLIST
CONDUIT(*, map_manager)
CONDUIT(map_manager, *)
CONDUIT(rb01, walker)
CONDUIT(walker, rb01)
ENDCONDUITLIST
"""


def two_robots(tmp_path, mode="realtime"):
    text = ("environment: {preset: indoor}\n"
            f"mode: {mode}\n"
            "robots:\n  - {id: rb01, priority: 5, source: [-15, -15], destination: [15, -15]}\n"
            "  - id: walker\n    free: {trace: {file: walk.ns2, format: ns2}}\n")
    return load_scenario(write_scenario(tmp_path, text))


def test_definition_kinds_match_the_scenario(tmp_path) -> None:
    d = parse_definition(DEFINITION, "exp.rune")
    assert [s.name for s in d.free_running] == ["walker"]
    assert d.in_barrier == ("map_manager", "rb01")
    assert [s.name for s in d.robots] == ["rb01", "walker"]
    assert cross_check(two_robots(tmp_path), d) == []
    wrong = parse_definition(DEFINITION.replace("SPACE(walker, local, tools.so.1)",
                                                "SPACE(walker, local, robot.so.1)"), "exp.rune")
    [p] = cross_check(two_robots(tmp_path), wrong)
    assert str(p).startswith("exp.rune:7:7: ") and "register its image as kind free" in str(p)


def test_fast_mode_with_a_free_space_is_an_error_at_its_space(tmp_path) -> None:
    d = parse_definition(DEFINITION, "exp.rune")
    [p] = cross_check(two_robots(tmp_path, "fast"), d)
    assert str(p).startswith("exp.rune:7:7: ") and "must be realtime, not fast" in str(p)


def test_world_moves_a_free_robot_along_its_trace_and_it_never_arrives(tmp_path) -> None:
    s = two_robots(tmp_path)
    w = World.from_scenario(s)
    i = w.index["walker"]
    trace = s.robot("walker").free.trajectory
    for k in range(40):
        w.advance(k * 0.25, (k + 1) * 0.25)
        assert tuple(w.position[i]) == pytest.approx(at(trace, (k + 1) * 0.25), abs=1e-9)
    assert not w.arrived[i] and w.present[i]  # at its trace's end it stays, in the field
    ahead = w.trajectory_ahead(i, 2.0, 3)
    assert ahead[0] == pytest.approx([2.0, *at(trace, 2.0)]) and len(ahead) <= 3


def test_world_caps_a_free_robot_at_its_max_velocity(tmp_path) -> None:
    s = two_robots(tmp_path)
    slow = dataclasses.replace(s, robots=tuple(
        dataclasses.replace(r, max_velocity=0.5) if r.id == "walker" else r for r in s.robots))
    w = World.from_scenario(slow)
    i = w.index["walker"]
    before = w.position[i].copy()
    for k in range(4, 12):  # the trace asks 2 m/s from t = 1
        w.advance(k * 0.25, (k + 1) * 0.25)
    assert np.linalg.norm(w.position[i] - before) == pytest.approx(0.5 * 2.0, rel=1e-6)


def test_a_free_robot_is_seen_as_a_moving_body_once() -> None:
    """A thesis robot sees a free-running one in its visual range (it cannot hear it: the
    program speaks no protocol), once, as an obstacle with where it goes."""
    s = parse_scenario("environment: {preset: indoor}\nsensors: {visual_range: 8.0}\nrobots:\n"
                       "  - {id: rb01, priority: 1, source: [0, 0], destination: [0, 20]}\n"
                       "  - {id: cart, source: [6, 0], free: {waypoints: [[16, 0]], speed: 1}}\n"
                       "  - {id: far, source: [40, 0], free: {waypoints: [[40, 0]], speed: 1}}\n",
                       "<s>")
    w = World.from_scenario(s)
    seen = w.sense_free(0.0)
    assert [(w.ids[x.robot], w.ids[x.stopped]) for x in seen] == [("rb01", "cart")]
    assert w.sense_free(0.0) == []  # once per pair
    ahead = w.trajectory_ahead(w.index["cart"], 0.0, 5)
    assert ahead[0] == [0.0, 6.0, 0.0] and ahead[-1] == [10.0, 16.0, 0.0]


def test_world_fixes_are_the_step_s_copy_made_on_demand() -> None:
    wall = dt.datetime(2026, 12, 24, tzinfo=dt.UTC)
    pos, vel = np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([[0.5, 0.0], [0.0, 0.0]])
    fixes = WorldFixes(["a", "b"], 7.5, pos, vel, np.array([False, True]),
                       np.array([True, False]), wall)
    pos[0] = 99.0  # the world moves on: the step's fixes stay as they were
    assert dict(fixes) == {"a": Fix("a", 7.5, 1.0, 2.0, 0.5, 0.0, wall, False)}
    assert fixes.get("b") is None and fixes.get("nobody") is None  # absent, unknown


def test_geo_and_nmea_round_trip() -> None:
    fix = Fix("f", 3.0, 120.5, -43.25, 1.0, 0.0,
              dt.datetime(2026, 12, 24, 10, 11, 12, 340000, tzinfo=dt.UTC))
    lat, lon = to_geo(fix.x, fix.y)
    assert from_geo(lat, lon) == pytest.approx((120.5, -43.25), abs=1e-6)
    rmc, gga = nmea_sentences(fix).splitlines()
    assert rmc.startswith("$GPRMC,101112.34,A,") and ",241226," in rmc
    assert gga.startswith("$GPGGA,101112.34,")
    for sentence in (rmc, gga):
        x, y = from_geo(*parse_nmea_position(sentence))
        assert (x, y) == pytest.approx((120.5, -43.25), abs=0.01)  # 6 decimals of a minute
    assert rmc.split(",")[8] == "90.0"  # heading east
    with pytest.raises(ValueError, match="checksum"):
        parse_nmea_position(rmc[:-2] + ("00" if rmc[-2:] != "00" else "11"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_position_service_http_and_gpsd_over_real_sockets() -> None:
    http_port, gpsd_port = free_port(), free_port()
    service = PositionService("127.0.0.1", {"127.0.0.1": "pilot"}, {"pilot"}, http_port,
                              gpsd_port)
    try:
        url = f"http://127.0.0.1:{http_port}"
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"{url}/v1/position", timeout=5)
        assert err.value.code == 503  # nothing stepped yet
        now = dt.datetime.now(dt.UTC)
        service.publish({"pilot": Fix("pilot", 1.0, 3.0, 4.0, 0.0, 0.5, now)})
        here = json.load(urllib.request.urlopen(f"{url}/v1/position", timeout=5))
        assert (here["space"], here["t"], here["x"], here["y"]) == ("pilot", 1.0, 3.0, 4.0)
        assert here["heading_deg"] == 0.0 and here["speed"] == 0.5
        post = urllib.request.Request(f"{url}/v1/velocity", data=b'{"vx": 1, "vy": 0}',
                                      method="POST")
        assert urllib.request.urlopen(post, timeout=5).status == 202
        bad = urllib.request.Request(f"{url}/v1/waypoints", data=b'{"waypoints": [[1]]}',
                                     method="POST")
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(bad, timeout=5)
        assert err.value.code == 422 and b"waypoints[0]" in err.value.read()
        assert service.take_steering()["pilot"].velocity == (1.0, 0.0)
        assert service.take_steering() == {}

        with socket.create_connection(("127.0.0.1", gpsd_port), timeout=5) as gps:
            reader = gps.makefile("rb")
            assert json.loads(reader.readline())["class"] == "VERSION"
            gps.sendall(b'?WATCH={"enable":true,"nmea":true,"json":true};')
            assert json.loads(reader.readline())["class"] == "DEVICES"
            assert json.loads(reader.readline())["nmea"] is True
            current = [reader.readline().decode().strip() for _ in range(3)]  # as gpsd does
            assert from_geo(*parse_nmea_position(current[0])) == pytest.approx((3.0, 4.0),
                                                                               abs=0.01)
            service.publish({"pilot": Fix("pilot", 1.25, 6.0, -2.0, 0.0, 0.5, now)})
            lines = [reader.readline().decode().strip() for _ in range(3)]
            assert lines[0].startswith("$GPRMC") and lines[1].startswith("$GPGGA")
            assert from_geo(*parse_nmea_position(lines[1])) == pytest.approx((6.0, -2.0),
                                                                             abs=0.01)
            tpv = json.loads(lines[2])
            assert tpv["class"] == "TPV" and tpv["rune"] == {"t": 1.25, "x": 6.0, "y": -2.0}
            assert math.isclose(from_geo(tpv["lat"], tpv["lon"])[0], 6.0, abs_tol=1e-6)
    finally:
        service.close()


def test_position_service_refuses_who_is_no_space() -> None:
    http_port = free_port()
    service = PositionService("127.0.0.1", {"10.9.9.9": "other"}, set(), http_port,
                              free_port())
    try:
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"http://127.0.0.1:{http_port}/v1/position", timeout=5)
        assert err.value.code == 403
    finally:
        service.close()


def test_free_running_spaces_across_a_swarm_are_refused_before_anything_starts(tmp_path) -> None:
    from fakes import FakeRuntime

    from rune_master.control.api_models import ExperimentCreate
    from rune_master.control.inputs import InputRefused
    from rune_master.control.testbed import Testbed
    from rune_master.site.placement import Node

    class TwoNodes(FakeRuntime):
        def nodes(self):
            return [Node("n1", "10.0.0.1"), Node("n2", "10.0.0.2")], "n1", True

    runtime = TwoNodes()
    scenario = ("environment: {preset: indoor}\nmode: realtime\nrobots:\n"
                "  - {id: rb01, priority: 5, source: [-15, -15], destination: [15, -15]}\n"
                f"  - {{id: walker, free: {{trace: {{text: {json.dumps(NS2)}, format: ns2}}}}}}\n")
    definition = DEFINITION.replace("SPACE(walker, local, tools.so.1)",
                                    "SPACE(walker, n2, tools.so.1)")
    with pytest.raises(InputRefused, match="free-running spaces run on one engine") as err:
        Testbed(runtime, "t", tmp_path).create(ExperimentCreate(
            scenario_text=scenario, definition_text=definition))
    assert "<definition_text>:7:" in str(err.value)  # the walker's SPACE
    assert runtime.calls == []
