"""Faults with real containers: what crossed the experiment network, who was failed, what is left.

* A probe matrix between every pair of robots before, during and after a partition and an
  isolation: the exact blocked set, empty again after healing; the barrier and the Map Manager
  (management network) go on meanwhile.
* A robot killed mid-run in scenario 3: the others arrive with 0 collisions; the dead robot is
  sensed as an obstacle and the robot whose path crosses it plans round it.
* A pause under the barrier timeout (the step waits) and over it (the robot is failed).
* The Map Manager killed: the run ends ``failed`` with the reason, results written.
* The master SIGKILLed while a partition and a link fault are in force: its scheduler exits and
  ``rune down`` of the experiment leaves nothing of it.
"""

from __future__ import annotations

import json
import math
from itertools import permutations
from pathlib import Path

import httpx
import pytest
from container_probes import ECHO, PORT, PYTHON, REACH, udp_bound
from master_process import (
    assert_down_leaves_nothing_of,
    assert_schedulers_exit,
    rune,
    rune_serve,
    schedulers_of,
)
from rune_text import rune_definition, side_by_side
from waiting import wait_for

from runespace.logs import read_jsonl

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow]

ROBOTS = ("rb01", "rb02", "rb03", "rb04")
#: Four robots side by side (every pair in range), driving the same way for minutes.
NEAR = side_by_side(4, "faults-near", mode="realtime", time_limit_s=600, spacing_m=3,
                    length_m=250)
TWO = side_by_side(2, "faults-two", mode="fast", time_limit_s=60, length_m=20)


def _start(client: httpx.Client, scenario: str, robots=ROBOTS, mode: str | None = None) -> str:
    body = {"scenario_text": scenario,
            "definition_text": rune_definition(dict.fromkeys(robots, "local"))}
    if mode:
        body["mode"] = mode
    created = client.post("/v1/experiments", json=body)
    assert created.status_code == 201, created.text
    exp = created.json()["id"]
    client.post(f"/v1/experiments/{exp}/start")
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= 2, 180,
             lambda: client.get(f"/v1/experiments/{exp}").text)
    return exp


def _inject(client: httpx.Client, exp: str, fault: dict) -> dict:
    """Post one fault now; return its journal entry once it is applied and shaped."""
    posted = client.post(f"/v1/experiments/{exp}/faults", json=fault)
    assert posted.status_code == 201, posted.text
    return _shaped(client, exp, posted.json()[0]["id"], "applied", 30)


def _healed(client: httpx.Client, exp: str, fid: str) -> dict:
    """Wait for a network fault to heal; return its journal entry once the healing step's ΔQ
    is shaped (the step after it released, as for :func:`_inject`)."""
    return _shaped(client, exp, fid, "healed", 60)


def _shaped(client: httpx.Client, exp: str, fid: str, outcome: str, timeout_s: float) -> dict:
    """The fault's journal entry once it is ``outcome`` and the step after that has released
    (so the step's ΔQ is in the shaper)."""
    entry = wait_for(lambda: _entry(client, exp, fid, outcome), timeout_s,
                     lambda: f"fault {fid} {outcome}: {_journal(client, exp)}")
    step = entry[f"{outcome}_step"]
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= step + 1, 30,
             f"the step after the fault {outcome}")
    return entry


def _journal(client: httpx.Client, exp: str) -> list[dict]:
    return client.get(f"/v1/experiments/{exp}/faults").json()


def _entry(client: httpx.Client, exp: str, fid: str, outcome: str) -> dict | None:
    for entry in client.get(f"/v1/experiments/{exp}/faults").json():
        if entry["id"] == fid and entry["outcome"] == outcome:
            return entry
    return None


class Matrix:
    """Every ordered robot pair, probed with real datagrams on the experiment network."""

    def __init__(self, docker_client, testbed, exp: str) -> None:
        self.directory = testbed.get(exp).directory
        self.containers = {r: docker_client.containers.get(f"rune-{exp}-{r}") for r in ROBOTS}
        for c in self.containers.values():
            c.exec_run([PYTHON, "-c", ECHO], detach=True)
        for r, c in self.containers.items():
            wait_for(lambda c=c: udp_bound(c, PORT), 30, f"the echo in {r} to listen")

    def blocked(self) -> set[tuple[str, str]]:
        """Pairs (a, b) where none of a's datagrams to b's echo came back."""
        ip = {r: self.directory[r].experiment_ip for r in ROBOTS}
        out = set()
        for a, c in self.containers.items():
            others = [b for b in ROBOTS if b != a]
            run = c.exec_run([PYTHON, "-c", REACH, "10", *(ip[b] for b in others)])
            assert run.exit_code == 0, run.output
            got = json.loads(run.output.decode().strip().splitlines()[-1])
            out |= {(a, b) for b in others if got[ip[b]] == 0}
        return out


def _across(*groups: tuple[str, ...]) -> set[tuple[str, str]]:
    side = {r: i for i, g in enumerate(groups) for r in g}
    return {(a, b) for a, b in permutations(ROBOTS, 2) if side[a] != side[b]}


def test_partition_and_isolation_block_exactly_their_pairs_and_heal(master, docker_client):
    client, testbed, _ = master
    exp = _start(client, NEAR)
    matrix = Matrix(docker_client, testbed, exp)
    assert matrix.blocked() == set(), "every pair is in range before any fault"

    partition = _inject(client, exp, {"for_s": 25, "partition": [["rb01", "rb02"], ["rb03"]]})
    assert partition["groups"] == [["rb01", "rb02"], ["rb03"], ["rb04"]]
    status = client.get(f"/v1/experiments/{exp}").json()
    assert status["faults_in_force"] == [f"{partition['id']}: partition rb01,rb02 | rb03 | rb04"]
    step = status["step"]
    assert matrix.blocked() == _across(("rb01", "rb02"), ("rb03",), ("rb04",))
    # the management network is untouched: the barrier and the Map Manager's round go on
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= step + 8, 30,
             "steps during the partition")
    _healed(client, exp, partition["id"])
    assert matrix.blocked() == set()

    isolation = _inject(client, exp, {"for_s": 15, "isolate": "rb02"})
    assert isolation["targets"] == ["rb02"]
    assert matrix.blocked() == _across(("rb02",), ("rb01", "rb03", "rb04"))
    _healed(client, exp, isolation["id"])
    assert matrix.blocked() == set()
    status = client.get(f"/v1/experiments/{exp}").json()
    assert status["state"] == "running"
    assert all(s["state"] == "live" for s in status["spaces"]), status["spaces"]


def _scenario3_with(repo_root: Path, tmp_path: Path, faults: str) -> Path:
    folder = tmp_path / "scenario3-faults"
    folder.mkdir()
    text = (repo_root / "scenarios/scenario3/scenario.yaml").read_text()
    (folder / "scenario.yaml").write_text(text + "faults:\n" + faults)
    (folder / "experiment.rune").write_text(
        (repo_root / "scenarios/scenario3/experiment.rune").read_text())
    return folder


def test_a_robot_killed_in_scenario3_stays_an_obstacle_that_the_others_avoid(
        master, repo_root):
    client, testbed, tmp_path = master
    # rb03 stops at about (31.1, 27.8) at 5 s; rb09 drives (30, 0) → (30, 30) straight through it
    folder = _scenario3_with(repo_root, tmp_path, "  - {at_s: 5, kill: rb03}\n")
    created = client.post("/v1/experiments", json={
        "scenario": str(folder / "scenario.yaml"), "definition": str(folder / "experiment.rune"),
        "mode": "fast"})
    assert created.status_code == 201, created.text
    exp = created.json()["id"]
    client.post(f"/v1/experiments/{exp}/start")
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["state"] in ("stopped", "failed"),
             600, lambda: client.get(f"/v1/experiments/{exp}").text)
    run = testbed.get(exp)
    assert run.state == "stopped", run.why
    assert run.why == "every live robot arrived (1 out of the run)"
    summary = json.loads((run.folder / "summary.json").read_text())
    assert summary["collisions"] == 0, summary
    assert summary["faults"]["applied"] == 1, summary["faults"]
    (journal,) = [e for e in read_jsonl(run.folder / "faults.jsonl") if e["outcome"] == "applied"]
    assert journal["targets"] == ["rb03"] and journal["step"] == 20

    logs = run.logs_path
    mm = read_jsonl(logs / "map_manager" / "map_manager.jsonl")
    (out,) = [e for e in mm if e["event"] == "robot_out"]
    assert out["robot"] == "rb03" and out["step"] == 20
    dead = out["position"]
    sighted = {e["robot"]: e for e in mm if e["event"] == "detect_obstacle"
               and e.get("obstacle") == "rb03"}
    assert "rb09" in sighted, sorted(sighted)
    arrived = {e["robot"] for e in mm if e["event"] == "arrival"}
    assert arrived == {f"rb{i:02d}" for i in range(1, 11)} - {"rb03"}
    # rb09 plans again at the step it is told of rb03, and passes clear of it
    rb09 = read_jsonl(logs / "rb09" / "rb09.jsonl")
    told = next(e["step"] for e in rb09 if e["event"] == "hardware" and e.get("id") == "rb03")
    assert told == sighted["rb09"]["step"]
    planned = [e for e in rb09 if e["event"] == "step" and e["step"] == told]
    assert planned and "plan_ms" in planned[0], planned
    gap = min(math.dist(e["position"], dead) for e in rb09 if e["event"] == "step")
    assert gap >= 2.0, f"rb09 came within {gap:.2f} m of the dead rb03 (radii 1 + 1)"
    # the dead robot's logs, up to the kill, were collected
    rb03 = read_jsonl(logs / "rb03" / "rb03.jsonl")
    assert max(e.get("step", -1) for e in rb03) >= 15


def test_a_pause_under_the_barrier_timeout_waits_and_over_it_fails_the_robot(master):
    client, testbed, _ = master
    # real time: a step that waits for a frozen robot overruns its Δ
    exp = _start(client, TWO.replace("time_limit_s: 60", "time_limit_s: 600")
                 .replace("20.0", "200.0"), robots=("rb01", "rb02"), mode="realtime")
    run = testbed.get(exp)
    timeout_s = run.settings.timeouts.barrier_s

    def steps() -> dict[int, dict]:
        return {e["step"]: e for e in run.log.events if e.get("event") == "step"}

    short = _inject(client, exp, {"for_s": timeout_s / 3, "pause": "rb02"})
    k = short["applied_step"]
    healed = wait_for(lambda: _entry(client, exp, short["id"], "healed"), 30,
                      lambda: f"the thaw: {_journal(client, exp)}")
    # rb02 froze waiting at barrier k and cannot arrive at k + 1 until it thaws: the engine
    # holds at k + 1, so the thaw is made at step k however late the engine's reply to the
    # unpause comes (the run catches up meanwhile)
    assert healed["healed_step"] == k, (short, healed)
    step_k, waited = steps()[k], steps()[k + 1]  # _inject saw k + 1 released
    # step k + 1 is the one that waited: from release k to its last arrival, at least the
    # part of the freeze still to come at release k (the step event's wall is after it)
    frozen_after_release_s = short["applied_wall"] + short["for_s"] - step_k["wall"]
    assert waited["ms"]["spaces"] >= frozen_after_release_s * 1000 - 5, (short, step_k, waited)
    assert waited["overrun"], (short, step_k, waited)
    assert "rb02" not in run.barrier.failed, run.barrier.failed

    long = _inject(client, exp, {"for_s": timeout_s + 4, "pause": "rb02"})
    # _inject saw the step after the freeze released: only the barrier timeout could end it
    assert run.barrier.failed.get("rb02", "").startswith(
        f"missed barrier {long['applied_step'] + 1}"), run.barrier.failed
    step = client.get(f"/v1/experiments/{exp}").json()["step"]
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= step + 8, 30,
             "the run to go on without rb02")
    wait_for(lambda: _entry(client, exp, long["id"], "healed"), 30,
             lambda: f"the late thaw: {_journal(client, exp)}")
    status = client.get(f"/v1/experiments/{exp}").json()
    assert status["state"] == "running", status


def test_killing_the_map_manager_fails_the_run_cleanly_with_its_results(master):
    client, testbed, _ = master
    exp = _start(client, TWO, robots=("rb01", "rb02"))
    posted = client.post(f"/v1/experiments/{exp}/faults", json={"kill": "map_manager"})
    assert posted.status_code == 201, posted.text
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["state"] in ("stopped", "failed"),
             120, "the run to end")
    status = client.get(f"/v1/experiments/{exp}").json()
    assert status["state"] == "failed"
    assert "the Map Manager failed: killed by fault" in status["why"], status["why"]
    run = testbed.get(exp)
    meta = json.loads((run.folder / "run.json").read_text())
    assert meta["state"] == "failed" and meta["leftovers"] == []
    assert (run.folder / "summary.json").exists()
    assert (run.logs_path / "map_manager" / "map_manager.jsonl").exists()
    assert [e["outcome"] for e in read_jsonl(run.folder / "faults.jsonl")] == ["applied"]


def test_bad_faults_over_rest_are_422_naming_the_field(master):
    client, _, _ = master
    exp = _start(client, TWO.replace("mode: fast", "mode: realtime"), robots=("rb01", "rb02"))
    for body, field in (({"kill": "rb09"}, "kill"), ({"for_s": 0, "pause": "rb01"}, "for_s"),
                        ({"partition": [["rb01"], []]}, "partition"),
                        ({"isolate": "map_manager", "for_s": 3}, "isolate")):
        reply = client.post(f"/v1/experiments/{exp}/faults", json=body)
        assert reply.status_code == 422, (body, reply.text)
        assert field in json.dumps(reply.json()["detail"]), (body, reply.text)
    client.post(f"/v1/experiments/{exp}/faults", json={"at_s": 500, "for_s": 5, "pause": "rb01"})
    clash = client.post(f"/v1/experiments/{exp}/faults",
                        json={"at_s": 501, "for_s": 5, "pause": "rb01"})
    assert clash.status_code == 422 and "paused twice" in clash.text, clash.text
    assert [e["outcome"] for e in client.get(f"/v1/experiments/{exp}/faults").json()] \
        == ["planned"]


def test_rune_down_leaves_nothing_after_the_master_dies_during_a_partition_and_a_link_fault(
        repo_root, docker_client, robot_image, root_user, tmp_path):
    with rune_serve(repo_root, tmp_path, 18471, "faults-crash-token") as (client, env, master):
        exp = _start(client, NEAR)
        _inject(client, exp, {"for_s": 300, "partition": [["rb01", "rb02"]]})
        _inject(client, exp, {"for_s": 300, "link": {"src": "rb01", "dst": "rb02",
                                                      "delay_ms": 40, "both": True}})
        journal = next((tmp_path / "results").glob("*/faults.jsonl"))
        assert [e["outcome"] for e in read_jsonl(journal)] == ["applied", "applied"]
        schedulers = schedulers_of(master.pid)  # this master's, not another run's
    # the journal survives its master: both faults applied, neither healed
    assert [(e["kind"], e["outcome"]) for e in read_jsonl(journal)] == [
        ("partition", "applied"), ("link", "applied")]
    left = rune(repo_root, env, "verify")
    assert left.returncode == 1 and f"container rune-{exp}-rb01" in left.stdout, \
        "the run's containers are still there: " + left.stdout
    assert_schedulers_exit(schedulers)
    assert_down_leaves_nothing_of(repo_root, env, docker_client, exp, schedulers)
