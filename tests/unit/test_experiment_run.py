"""One experiment's life with a fake engine and fake namespaces: no Docker, no root.

The run, its barrier, step engine, ΔQ table and results files are the real ones; the container
engine (:class:`FakeRuntime`), the namespaces it hands out (:class:`FakeNetns`) and the shaper
(:class:`RecordingShaper`) record what they are asked. The spaces are coroutines speaking the
barrier's own API. So bring-up order, the CONDUIT rules each namespace gets, what the shaper
is handed each step, and the one way every run ends (logs, teardown, ``run.json``) are checked
for every outcome: finished, stopped during bring-up, failed in bring-up or at a step.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

from fakes import FakeRuntime
from polling import within
from recording_shaper import RecordingShaper
from rune_text import rune_definition, side_by_side

from channel.shaper import ShaperError
from rune_master.control.api_models import ExperimentCreate
from rune_master.control.testbed import read_experiment
from rune_master.defaults import Timeouts
from rune_master.run.lifecycle import ExperimentRun
from rune_master.run.settings import RunSettings
from rune_master.site.engine_site import EngineSite
from rune_master.step.barrier import StepBarrier
from runespace.protocol import Stop, WorldReport

SCENARIO = side_by_side(3, "pair", sigma=0.0, mode="fast", time_limit_s=2.0, length_m=30)
# rb03 may send to rb01 only; rb01 and rb02 to each other; everyone to and from the Map Manager
DEFINITION = rune_definition({"rb[01-03]": "local"},
                             [("rb01", "rb02"), ("rb02", "rb01"), ("rb03", "rb01")])


class Endpoint:
    """What the space endpoint's server is to the run: something to close."""

    def __init__(self) -> None:
        self.served: list[tuple[str, int]] = []
        self.closed = False

    async def serve(self, host: str, port: int) -> Endpoint:
        self.served.append((host, port))
        return self

    def close(self) -> None:
        self.closed = True


class Recorder(RecordingShaper):
    """The recording shaper, also keeping every attach (teardown forgets the layouts)."""

    def __init__(self) -> None:
        super().__init__()
        self.attached: list[tuple[str, str, str, dict[str, str]]] = []

    def attach(self, node_id, netns, ifname, peers) -> None:
        super().attach(node_id, netns, ifname, peers)
        self.attached.append((node_id, netns.path, ifname, dict(peers)))


def make_run(tmp_path: Path, runtime: FakeRuntime, shaper=None,
             bringup_concurrency: int = 4) -> ExperimentRun:
    experiment = read_experiment(ExperimentCreate(scenario_text=SCENARIO,
                                                  definition_text=DEFINITION))
    settings = RunSettings(image_tag="t", mode="fast", results_dir=tmp_path / "results",
                           compose_dir=tmp_path / "compose", write_summary=False,
                           timeouts=Timeouts(barrier_s=2.0, first_barrier_s=2.0,
                                             first_barrier_per_space_s=0.0),
                           bringup_concurrency=bringup_concurrency)
    shaper = shaper or Recorder()
    return ExperimentRun("e1", experiment, EngineSite(runtime, lambda name: shaper), settings)


async def space(barrier: StepBarrier, name: str, world: bool) -> int:
    """A space at every barrier until the Stop; the Map Manager reports where robots are."""
    k = 0
    while True:
        report = WorldReport(positions={"rb01": (0.0, 0.0), "rb02": (0.0, 5.0),
                                        "rb03": (0.0, 10.0)}) if world else None
        reply = await barrier.arrive(name, k, report)
        if isinstance(reply, Stop):
            return k
        k += 1


async def until_ready_or_over(run: ExperimentRun, started: asyncio.Task) -> None:
    """Until bring-up is done (the spaces may come) or the run ended without it."""
    ready = asyncio.create_task(run.ready.wait())
    try:
        await within(asyncio.wait({started, ready}, return_when=asyncio.FIRST_COMPLETED), 30,
                     lambda: f"bring-up to end (state {run.state}, why {run.why})")
    finally:
        ready.cancel()


async def run_to_the_end(run: ExperimentRun, endpoint: Endpoint) -> list[int]:
    started = asyncio.create_task(run.start(endpoint.serve))
    await until_ready_or_over(run, started)
    spaces = [asyncio.create_task(space(run.barrier, n, n == "map_manager"))
              for n in run.experiment.definition.names] if run.ready.is_set() else []
    await started
    return [await s for s in spaces]


def shaper_of(run: ExperimentRun) -> RecordingShaper:
    return run.site.shaper_factory("record")  # type: ignore[attr-defined]


def test_a_run_brings_up_in_order_steps_and_ends_the_one_way(tmp_path):
    runtime, endpoint = FakeRuntime(), Endpoint()
    run = make_run(tmp_path, runtime)
    steps = asyncio.run(run_to_the_end(run, endpoint))
    assert run.state == "stopped" and "time limit" in run.why
    assert min(steps) >= 8  # 2 s of 250 ms steps, every space to the end
    kinds = [call for call, _ in runtime.calls]
    assert kinds[:2] == ["create_network", "create_network"]
    assert sorted(n for c, n in runtime.calls if c == "run_space") == [
        "rune-e1-map_manager", "rune-e1-rb01", "rune-e1-rb02", "rune-e1-rb03"]
    assert list(run.directory) == ["map_manager", "rb01", "rb02", "rb03"]  # plan order
    # containers, then the namespaces (conduits for all four, then the shaper's three)
    assert kinds.index("netns") > max(i for i, k in enumerate(kinds) if k == "run_space")
    assert kinds[-1] == "remove" and kinds.count("archive") == 4
    # each container removed as soon as its logs were out, before the experiment's removal
    for name in run.directory:
        c = f"rune-e1-{name}"
        assert runtime.calls.index(("archive", c)) < runtime.calls.index(
            ("remove_stopped", c)) < len(runtime.calls) - 1
    # the spaces were told to stop one at a time, each gone before the next: the Map Manager
    # first (robots wait on its frame before they read the barrier)
    assert [n for c, n in runtime.calls if c == "wait_stopped"] == [
        "rune-e1-map_manager", "rune-e1-rb01", "rune-e1-rb02", "rune-e1-rb03"]
    management = runtime.removed_networks["rune-e1-management"][2]
    master = str(next(management.hosts()))
    assert endpoint.served == [(master, run.settings.space_port)] and endpoint.closed
    # each space's namespace got its CONDUIT rules on its management interface
    ips = {s: a.management_ip for s, a in run.directory.items()}
    for name in ips:
        c = runtime.removed[f"rune-e1-{name}"]
        (argv, ruleset), *_ = c.netns.calls
        assert argv == ["nft", "-f", "-"] and f"ip daddr {master} accept" in ruleset
        allowed = set(run.experiment.definition.peers(name))
        for other, ip in ips.items():
            assert (ip in ruleset.split("elements = {", 1)[-1].split("}")[0]) == (
                other in allowed), (name, other)
    # the shaper: every robot attached, on its experiment interface, with its conduit peers'
    # experiment addresses; every step's rows applied; all of it undone at teardown
    shaper = shaper_of(run)
    exp_ip = {s: a.experiment_ip for s, a in run.directory.items()}
    assert shaper.attached == [
        (r, f"/proc/fake/{r}/ns/net", "eth1",
         {p: exp_ip[p] for p in run.experiment.definition.peers(r) if p.startswith("rb")})
        for r in ("rb01", "rb02", "rb03")]
    assert not shaper.layouts, "closed at teardown"
    assert shaper.closed_with_namespaces_going, "the containers go next, their namespaces too"
    assert {node for node, _ in shaper.log} == {"rb01", "rb02", "rb03"}
    assert {p for node, delta in shaper.log if node == "rb03" for p in delta} == {"rb01"}
    meta = json.loads((run.folder / "run.json").read_text())
    assert meta["state"] == "stopped" and meta["leftovers"] == []
    assert (run.folder / "scenario.json").exists()
    assert (run.logs_path / "master.jsonl").exists()


def test_a_failure_half_way_through_bring_up_fails_the_run_and_tears_down(tmp_path):
    runtime = FakeRuntime(fail_on=lambda call, name: call == "run_space" and "rb02" in name)
    run = make_run(tmp_path, runtime)
    asyncio.run(run_to_the_end(run, Endpoint()))
    assert run.state == "failed"
    assert run.why == "bring-up: RuntimeError: injected: run_space rune-e1-rb02 refused"
    assert ("remove", "e1") in runtime.calls and not runtime.containers and not runtime.networks
    assert "netns" not in [c for c, _ in runtime.calls], "no namespace touched after a failure"
    events = [json.loads(x) for x in (run.logs_path / "master.jsonl").read_text().splitlines()]
    (error,) = [e for e in events if e["event"] == "error"]
    assert "Traceback" in error["traceback"] and error["why"] == run.why
    assert json.loads((run.folder / "run.json").read_text())["why"] == run.why


def test_a_refused_conduit_rule_fails_bring_up_naming_the_namespace(tmp_path):
    runtime = FakeRuntime()
    original = runtime.run_space

    def run_space(spec):
        name = original(spec)
        if spec.space == "rb02":
            runtime.containers[name].netns.answer = lambda argv: (1, "")
        return name

    runtime.run_space = run_space  # type: ignore[method-assign]
    run = make_run(tmp_path, runtime)
    asyncio.run(run_to_the_end(run, Endpoint()))
    assert run.state == "failed" and "conduit rules refused" in run.why
    assert "/proc/fake/rb02/ns/net" in run.why
    assert not runtime.containers


class FailingAt(RecordingShaper):
    def __init__(self, step: int) -> None:
        super().__init__()
        self.fail_at, self.calls = step, 0

    def apply_matrix(self, matrix) -> int:
        if self.calls == self.fail_at:
            raise ShaperError("injected: the kernel refused")
        self.calls += 1
        return super().apply_matrix(matrix)


def test_a_shaper_failing_at_a_step_fails_the_run_there_and_stops_every_space(tmp_path):
    runtime = FakeRuntime()
    run = make_run(tmp_path, runtime, FailingAt(3))
    steps = asyncio.run(run_to_the_end(run, Endpoint()))
    assert run.state == "failed" and run.why == "step 3: ShaperError: injected: the kernel refused"
    assert steps == [3, 3, 3, 3], "every space was told to stop at the failed barrier"
    assert not runtime.containers and not runtime.networks


def test_a_stop_during_bring_up_ends_it_there_and_tears_down(tmp_path):
    runtime = FakeRuntime()
    run = make_run(tmp_path, runtime, bringup_concurrency=1)  # one at a time: where is exact
    original = runtime.run_space

    def run_space(spec):
        if spec.space == "rb01":
            run.stop("deleted")  # as DELETE would, while containers come up
        return original(spec)

    runtime.run_space = run_space  # type: ignore[method-assign]
    asyncio.run(run_to_the_end(run, Endpoint()))
    assert (run.state, run.why) == ("stopped", "deleted")
    made = [n for c, n in runtime.calls if c == "run_space"]
    assert made == ["rune-e1-map_manager", "rune-e1-rb01"]
    assert not runtime.containers and not runtime.networks


def test_a_network_the_engine_will_not_remove_is_said_and_kept_apart(tmp_path):
    runtime = FakeRuntime()
    runtime.stuck.add("rune-e1-experiment")
    run = make_run(tmp_path, runtime)
    asyncio.run(run_to_the_end(run, Endpoint()))
    assert run.state == "stopped"
    (left,) = json.loads((run.folder / "run.json").read_text())["leftovers"]
    assert left == {"resource": "network", "name": "rune-e1-experiment",
                    "why": "has active endpoints", "engine_miscount": True}
    assert "restarting the daemon" in run.leftovers[0].text()


def test_robots_that_failed_are_detached_before_the_shaper_gets_the_step(tmp_path):
    from rune_master.site.node import NodeWork, SpaceOnNode

    run = make_run(tmp_path, FakeRuntime())
    shaper = RecordingShaper()
    work = run.site._work = NodeWork(shaper, "10.0.0.1")  # type: ignore[attr-defined]  # as prepared
    work.prepare([
        SpaceOnNode(robot, runtime_netns(robot), f"10.0.1.{i}", f"10.0.0.{i + 2}", (),
                    {p: f"10.0.0.{j + 2}" for j, p in enumerate(run.robots)
                     if p in run.deltaq.peers[robot]})
        for i, robot in enumerate(run.robots)])
    run.barrier.fail("rb02", "missed barrier 4")
    run.deltaq.update({"rb01": (0, 0), "rb02": (0, 5), "rb03": (0, 10)}, {})
    changed = asyncio.run(run._shape_step(run.deltaq.snapshot()))
    assert set(shaper.layouts) == {"rb01", "rb03"} and work.attached == {"rb01", "rb03"}
    assert changed == 2  # rb01 → rb02 and rb03 → rb01 come into range; rb02 sends nothing


def runtime_netns(robot: str):
    from fakes import FakeNetns

    i = int(robot[2:])
    return FakeNetns(f"/proc/fake/{robot}/ns/net",
                     {f"10.0.1.{i - 1}": "eth0", f"10.0.0.{i + 1}": "eth1"})


FREE_SCENARIO = """\
environment: {preset: indoor, sigma: 0.0}
mode: realtime
time_limit_s: 2.0
robots:
  - {id: rb01, priority: 1, source: [0, 0], destination: [30, 0]}
  - {id: rb02, priority: 2, source: [0, 5], destination: [30, 5]}
  - {id: rb03, source: [0, 10], free: {waypoints: [[0, 10]], speed: 1.0}}
"""
FREE_DEFINITION = """\
BGNMODULELIST
MODULE(tools.so.*, free, free-tools)
ENDMODULELIST
BGNSPACELIST
SPACE(map_manager, local, map_manager.so.1)
SPACE(rb[01-02], local, robot.so.1)
SPACE(rb03, local, tools.so.1)
ENDSPACELIST
BGNCONDUITLIST
CONDUIT(*, *)
ENDCONDUITLIST
"""


class ProgramExitsAt(RecordingShaper):
    """At step ``at`` the free-running rb03's program has just exited: its namespace is gone
    (the shaper fails on it) before the watch has looked."""

    def __init__(self, runtime: FakeRuntime, at: int) -> None:
        super().__init__()
        self.runtime, self.at, self.calls, self.detached = runtime, at, 0, []

    def apply_matrix(self, matrix) -> int:
        self.calls += 1
        if self.calls == self.at:
            from rune_master.site.resources import ExitStatus

            self.runtime.containers["rune-e1-rb03"].exit = ExitStatus(3, "now")
        if "rb03" in self.layouts and self.calls >= self.at:
            raise ShaperError("node rb03 (eth1 in /proc/fake/rb03/ns/net): No such device")
        return super().apply_matrix(matrix)

    def detach(self, node_id: str) -> None:
        self.detached.append(node_id)
        super().detach(node_id)


def test_a_free_running_program_that_exits_is_out_of_the_run_and_the_run_goes_on(
        tmp_path, monkeypatch):
    from rune_master.site import bringup

    monkeypatch.setattr(bringup, "wait_listening", lambda ip, ports, timeout_s: None)
    runtime = FakeRuntime()
    shaper = ProgramExitsAt(runtime, at=3)
    experiment = read_experiment(ExperimentCreate(scenario_text=FREE_SCENARIO,
                                                  definition_text=FREE_DEFINITION))
    settings = RunSettings(image_tag="t", mode="realtime", results_dir=tmp_path / "results",
                           compose_dir=tmp_path / "compose", write_summary=False,
                           timeouts=Timeouts(barrier_s=2.0, first_barrier_s=2.0,
                                             first_barrier_per_space_s=0.0))
    run = ExperimentRun("e1", experiment, EngineSite(runtime, lambda name: shaper), settings)
    assert run.experiment.definition.in_barrier == ("map_manager", "rb01", "rb02")

    async def go() -> list[int]:
        started = asyncio.create_task(run.start(Endpoint().serve))
        await until_ready_or_over(run, started)
        spaces = [asyncio.create_task(space(run.barrier, n, n == "map_manager"))
                  for n in run.experiment.definition.in_barrier]  # rb03 keeps no barrier
        await started
        return [await s for s in spaces]

    steps = asyncio.run(go())
    assert run.state == "stopped" and "time limit" in run.why, run.why
    assert min(steps) >= 8  # the run went on to its end
    assert shaper.detached[0] == "rb03"  # out of the shaping from the step it was found
    free = runtime.removed["rune-e1-rb03"].spec
    assert "RUNE_SPACE_TOKEN" not in free.environment and "RUNE_MASTER_URL" not in free.environment
    assert free.environment["RUNE_GPSD"].endswith(":2947")
    events = [json.loads(x) for x in (run.logs_path / "master.jsonl").read_text().splitlines()]
    (exited,) = [e for e in events if e["event"] == "space_exited"]
    assert exited["space"] == "rb03" and exited["exit_code"] == 3
    meta = json.loads((run.folder / "run.json").read_text())
    assert meta["spaces_exited"]["rb03"]["exit_code"] == 3
    (status,) = (run.logs_path / "rb03").rglob("exit.json")  # its log: the program's own
    assert json.loads(status.read_text())["exit_code"] == 3
