"""The Map Manager and robots in real containers, stepped by a real master, over the shaped WLAN.

Each test writes a small scenario (fast mode, σ = 0 so that "connected" is a sharp range), runs
it to its time limit through the master's REST API, and reads what happened back from the
spaces' own JSON-lines logs (``GET /v1/experiments/{id}/logs``).
"""

from __future__ import annotations

import io
import json
import math
import tarfile
from collections import Counter

import pytest
from rune_text import rune_definition
from waiting import wait_for

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow]

INDOOR_RANGE_M = 18.26  # the indoor preset's range under the one definition of "connected"


def _scenario(robots: str, obstacles: str = "", time_limit_s: float = 60) -> str:
    return f"""
name: spaces-test
environment: {{preset: indoor, sigma: 0.0}}
robot_defaults: {{radius: 1.0, max_velocity: 0.5}}
sensors: {{visual_range: 10.0}}
planner: {{algorithm: 2, K: 10, d_min: 0.5, D_max: 5.0, l: 10.0, t: 0.2}}
step_ms: 250
time_limit_s: {time_limit_s}
mode: fast
on_arrival: leave
seed: 3
robots:
{robots}
{obstacles}
"""


def _definition(robots: list[str]) -> str:
    return rune_definition(dict.fromkeys(robots, "local"),
                           [(a, b) for a in robots for b in robots if a != b])


def run(client, scenario: str, robots: list[str], during=None, timeout_s: float = 240):
    """Create, start, optionally act while running, wait for the end; logs by space."""
    created = client.post("/v1/experiments", json={"scenario_text": scenario,
                                                    "definition_text": _definition(robots)})
    assert created.status_code == 201, created.text
    exp = created.json()["id"]
    assert client.post(f"/v1/experiments/{exp}/start").status_code == 200

    def status():
        return client.get(f"/v1/experiments/{exp}").json()

    started = wait_for(lambda: (status()["step"] >= 1 or status()["state"] in ("failed", "stopped"))
                       and status(), 180, lambda: f"the first steps: {status()}")
    assert started["state"] != "failed", started
    if during is not None:
        during(exp)
    final = wait_for(lambda: status()["state"] in ("stopped", "failed") and status(),
                     timeout_s, "the run to end")
    assert final["state"] == "stopped", final
    if not all(s["state"] == "live" for s in final["spaces"]):
        import docker

        outputs = {c.name: c.logs(tail=30).decode(errors="replace") for c in
                   docker.from_env().containers.list(all=True, filters={"name": f"rune-{exp}-"})}
        raise AssertionError(f"{final['spaces']}\n{outputs}")
    logs = client.get(f"/v1/experiments/{exp}/logs")
    assert logs.status_code == 200
    return exp, _space_logs(logs.content, ["map_manager", *robots]), final


def _space_logs(tarball: bytes, spaces: list[str]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    with tarfile.open(fileobj=io.BytesIO(tarball)) as tar:
        for member in tar.getmembers():
            name = member.name.rsplit("/", 1)[-1]
            if member.isfile() and name.removesuffix(".jsonl") in spaces:
                text = tar.extractfile(member).read().decode()
                out[name.removesuffix(".jsonl")] = [json.loads(x) for x in text.splitlines()
                                                    if x.strip()]
    assert set(out) == set(spaces), f"logs of {sorted(set(spaces) - set(out))} are missing"
    return out


def _steps(log: list[dict]) -> list[dict]:
    return [e for e in log if e["event"] == "step"]


def test_crossing_robots_meet_exchange_replan_and_part(master):
    client, _, _ = master
    robots = """  - {id: rb01, priority: 1, source: [-15.0, 0.0], destination: [25.0, 0.0]}
  - {id: rb02, priority: 2, source: [15.0, 0.0], destination: [-25.0, 0.0]}"""
    _, logs, _ = run(client, _scenario(robots, time_limit_s=60), ["rb01", "rb02"])
    mm = logs["map_manager"]
    detect = [e for e in mm if e["event"] == "detect_neighbourhood"]
    gone = [e for e in mm if e["event"] == "disappear_neighbourhood"]
    assert sorted(e["robot"] for e in detect) == ["rb01", "rb02"]
    assert all(e["distance"] <= INDOOR_RANGE_M for e in detect)
    met = detect[0]["step"]
    assert met > 0
    for me, other in (("rb01", "rb02"), ("rb02", "rb01")):
        log = logs[me]
        quiet = [e for e in _steps(log) if e["step"] < met]
        assert quiet and not any("sent" in e or "received" in e for e in quiet), \
            "out of range they exchange nothing"
        hw = [e for e in log if e["event"] == "hardware"]
        first = next(e for e in hw if e["type"] == "detect_neighbourhood")
        assert first["id"] == other and first["ip"].count(".") == 3
        assert any(e["type"] == "disappear_neighbourhood" and e["id"] == other for e in hw)
        assert any(e.get("received", {}).get(other) for e in _steps(log))
    assert any(e.get("plan_ms") is not None and e["step"] >= met for e in _steps(logs["rb01"])), \
        "the lower-priority robot replans"
    assert not any(e.get("plan_ms") is not None and e["step"] > 0 for e in _steps(logs["rb02"]))
    assert sorted(e["robot"] for e in gone) == ["rb01", "rb02"]
    assert all(e["distance"] > INDOOR_RANGE_M - 1 for e in gone)
    assert not [e for e in mm if e["event"] == "collision"]


def test_obstacle_is_detected_when_it_comes_within_the_visual_range(master):
    client, _, _ = master
    robots = "  - {id: rb01, priority: 1, source: [0.0, 0.0], destination: [35.0, 0.0]}"
    obstacles = "obstacles:\n  - {id: obs01, radius: 1.0, position: [20.0, 0.0]}"
    _, logs, _ = run(client, _scenario(robots, obstacles, time_limit_s=60), ["rb01"])
    seen = [e for e in logs["map_manager"] if e["event"] == "detect_obstacle"]
    assert len(seen) == 1 and seen[0]["obstacle"] == "obs01" and seen[0]["gap"] <= 10.0
    k = seen[0]["step"]
    steps = {e["step"]: e for e in _steps(logs["rb01"])}
    assert math.dist(steps[k - 1]["position"], (20.0, 0.0)) - 1.0 > 10.0, "not before"
    hw = [e for e in logs["rb01"] if e["event"] == "hardware" and e["type"] == "detect_obstacle"]
    assert [e["step"] for e in hw] == [k]
    assert steps[k].get("plan_ms") is not None, "the straight line hits it: plan again"
    assert not [e for e in logs["map_manager"] if e["event"] == "collision"]


def test_application_messages_are_lost_at_the_rate_of_the_channel(master):
    client, _, _ = master
    p = 0.3
    robots = """  - {id: rb01, priority: 1, source: [-30.0, 0.0], destination: [-30.0, -80.0],
     max_velocity: 0.05}
  - {id: rb02, priority: 2, source: [30.0, 0.0], destination: [30.0, -80.0],
     max_velocity: 0.05}"""

    def lossy(exp: str) -> None:
        body = {"loss": p, "delay_ms": 5, "jitter_ms": 0, "bandwidth_bps": 1e6}
        for src, dst in (("rb01", "rb02"), ("rb02", "rb01")):
            r = client.put(f"/v1/experiments/{exp}/links/{src}/{dst}", json=body)
            assert r.status_code == 200, r.text

    _, logs, _ = run(client, _scenario(robots, time_limit_s=250), ["rb01", "rb02"], lossy)
    # rb02 outranks rb01, so it refreshes its plan to rb01 every second; rb01 sends to rb02
    # only until it has heard rb02 (and when its plan changes): a few, perhaps all lost, too
    # few to measure a rate, but each must still be received or counted lost.
    for sender, receiver, enough in (("rb02", "rb01", 150), ("rb01", "rb02", 0)):
        sent = sum(e.get("sent", {}).get(receiver, 0) for e in _steps(logs[sender]))
        got = sum(e.get("received", {}).get(sender, 0) for e in _steps(logs[receiver]))
        lost = sum(e.get("lost", {}).get(sender, 0) for e in _steps(logs[receiver]))
        n = got + lost
        assert n >= enough, f"{sender}→{receiver}: only {n} messages"
        assert 0 <= sent - n <= 6, "every message is received or counted lost"
        if n >= 150:
            sigma = math.sqrt(p * (1 - p) / n)
            assert abs(lost / n - p) < 4 * sigma, f"{sender}→{receiver}: {lost}/{n} lost"


GARBAGE = r"""
import socket, sys
ip, port = sys.argv[1], int(sys.argv[2])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for data in (b"\xff\xfe not json", b'{"kind": "application"}', b"x" * 61000,
             b'{"kind":"application","id":"rb09","priority":1,"radius":1,'
             b'"trajectory":[[1,0,0],[0,1,1]],"seq":0,"step":0}'):
    s.sendto(data, (ip, port))
"""


def test_a_corrupted_message_is_logged_and_the_robot_keeps_stepping(master, docker_client):
    client, _, _ = master
    robots = "  - {id: rb01, priority: 1, source: [0.0, 0.0], destination: [30.0, 0.0]}"
    sent_at: list[int] = []

    def corrupt(exp: str) -> None:
        container = docker_client.containers.get(f"rune-{exp}-rb01")
        nets = container.attrs["NetworkSettings"]["Networks"]
        ip = nets[f"rune-{exp}-experiment"]["IPAddress"]
        sent_at.append(client.get(f"/v1/experiments/{exp}").json()["step"])
        code, out = container.exec_run(["/opt/rune/bin/python", "-c", GARBAGE, ip, "7200"])
        assert code == 0, out

    _, logs, final = run(client, _scenario(robots, time_limit_s=40), ["rb01"], corrupt)
    dropped = [e for e in logs["rb01"] if e["event"] == "dropped"]
    assert len(dropped) >= 3, dropped  # the oversized datagram may be cut by the kernel
    assert Counter(e["source"].split(":")[0] for e in dropped).most_common(1)[0][1] >= 3
    last = max(e["step"] for e in _steps(logs["rb01"]))
    assert last > sent_at[0] + 10 and final["step"] >= last, "it went on stepping"
