"""Bring-up of the spaces a few at a time (rune_master.site.bringup.BringUp.spaces), on a fake
engine that is slow enough for the starts to overlap. The real engine's side is in
tests/integration/test_run_lifecycle.py (a failure at the 3rd of 10 spaces leaves nothing)."""

from __future__ import annotations

import itertools
import threading
import time
from ipaddress import IPv4Network

import pytest
from fakes import FakeRuntime
from rune_text import rune_definition

from rune_master.control.api_models import ExperimentCreate
from rune_master.control.testbed import read_experiment
from rune_master.definitions import DefinitionError
from rune_master.site.bringup import BringUp, network_names, plan_spaces
from rune_master.site.resources import SpaceSpec
from runespace.startup import PROFILE_ENV


class SlowRuntime(FakeRuntime):
    """Each start takes 20 ms; counts how many are in flight at once. With ``together``, each
    start instead waits until that many are in flight (so a test of the concurrency does not
    depend on how the threads happen to be scheduled)."""

    def __init__(self, together: int = 0) -> None:
        super().__init__()
        self.in_flight = 0
        self.most_in_flight = 0
        self._count = threading.Lock()
        self._together = threading.Barrier(together, timeout=10) if together else None

    def run_space(self, spec: SpaceSpec) -> str:
        with self._count:
            self.in_flight += 1
            self.most_in_flight = max(self.most_in_flight, self.in_flight)
        try:
            if self._together is not None:
                try:
                    self._together.wait()
                except threading.BrokenBarrierError:
                    raise AssertionError(f"{spec.space}: {self.in_flight} start(s) in flight "
                                         f"at once, never {self._together.parties}") from None
            else:
                time.sleep(0.02)  # the fake engine's start takes a while: starts overlap
            return super().run_space(spec)
        finally:
            with self._count:
                self.in_flight -= 1


def specs(n: int) -> list[SpaceSpec]:
    return [SpaceSpec("e1", f"rb{i:02d}", "robot", "robot:t", ["mgmt", "exp"])
            for i in range(1, n + 1)]


def runtime_with_networks(runtime: FakeRuntime) -> FakeRuntime:
    runtime.create_network("e1", "mgmt", "management", IPv4Network("10.1.0.0/16"))
    runtime.create_network("e1", "exp", "experiment", IPv4Network("10.2.0.0/16"))
    return runtime


def test_spaces_start_a_few_at_a_time_and_come_back_in_plan_order() -> None:
    runtime = runtime_with_networks(SlowRuntime(together=4))  # 12 starts: 3 rounds of 4
    seen: list[tuple[int, int]] = []
    directory = BringUp(runtime, "e1").spaces(
        specs(12), lambda what, done, total: seen.append((done, total)), concurrency=4)
    assert runtime.most_in_flight == 4
    assert list(directory) == [s.space for s in specs(12)]
    ips = [a.experiment_ip for a in directory.values()]
    assert len(set(ips)) == 12 and all(ip and ip.startswith("10.2.") for ip in ips)
    assert seen == [(i, 12) for i in range(1, 13)]


def test_one_at_a_time_when_asked() -> None:
    runtime = runtime_with_networks(SlowRuntime())
    BringUp(runtime, "e1").spaces(specs(5), lambda *a: None, concurrency=1)
    assert runtime.most_in_flight == 1
    assert [n for c, n in runtime.calls if c == "run_space"] == [
        f"rune-e1-rb{i:02d}" for i in range(1, 6)]


class FailsWithOthersInFlight(FakeRuntime):
    """rb05's start fails once rb06, rb07 and rb08 are in flight beside it; those are held
    until bring-up has seen the failure (``BringUp.start_failed``), then finish."""

    def __init__(self) -> None:
        super().__init__(fail_on=lambda call, name: call == "run_space"
                         and name == "rune-e1-rb05")
        self.bringup: BringUp | None = None
        self.in_flight: set[str] = set()
        self._changed = threading.Condition()

    def run_space(self, spec: SpaceSpec) -> str:
        later = {"rb06", "rb07", "rb08"}
        with self._changed:
            self.in_flight.add(spec.space)
            self._changed.notify_all()
            if spec.space == "rb05":
                assert self._changed.wait_for(lambda: later <= self.in_flight, 10), \
                    f"in flight beside rb05: {sorted(self.in_flight)}"
        try:
            if spec.space > "rb05":
                assert self.bringup is not None and self.bringup.start_failed.wait(10), \
                    f"{spec.space}: bring-up never saw rb05 fail"
            return super().run_space(spec)
        finally:
            with self._changed:
                self.in_flight.discard(spec.space)


def test_the_first_failure_ends_bring_up_and_undo_removes_what_was_started() -> None:
    runtime = runtime_with_networks(FailsWithOthersInFlight())
    bringup = runtime.bringup = BringUp(runtime, "e1")
    with pytest.raises(RuntimeError, match="injected: run_space rune-e1-rb05 refused"):
        bringup.spaces(specs(20), lambda *a: None, concurrency=4)
    started = [n for c, n in runtime.calls if c == "run_space"]
    # those in flight when rb05 failed finish; none is begun after them (rb09 was next)
    assert sorted(started) == [f"rune-e1-rb{i:02d}" for i in range(1, 9)], started
    assert "rb05" in bringup.spaces_made
    bringup.undo()
    assert not runtime.containers and not runtime.networks


def test_a_stop_seen_by_check_ends_bring_up_there() -> None:
    runtime = runtime_with_networks(SlowRuntime())
    calls = itertools.count(1)  # next() is atomic: check runs on several threads

    def check() -> None:
        if next(calls) > 6:
            raise InterruptedError("stopped")

    with pytest.raises(InterruptedError):
        BringUp(runtime, "e1").spaces(specs(20), lambda *a: None, check, concurrency=4)
    assert len([c for c, _ in runtime.calls if c == "run_space"]) == 6


SCENARIO = """
name: t
environment: {preset: indoor}
robots:
  - {id: rb01, priority: 1, source: [0, 0], destination: [10, 0]}
  - {id: rb02, priority: 2, source: [0, 5], destination: [10, 5]}
step_ms: 250
time_limit_s: 10
"""


def test_the_spaces_asked_for_are_profiled_and_an_unknown_one_is_refused() -> None:
    body = ExperimentCreate(scenario_text=SCENARIO,
                            definition_text=rune_definition({"rb[01-02]": "local"}),
                            profile=["rb02"])
    exp = read_experiment(body)
    names = [s.name for s in exp.definition.spaces]
    specs = plan_spaces(exp, "e1", "t", network_names("e1"), "http://m:1",
                        {n: "tok" for n in names}, profile=body.profile)
    assert {s.space for s in specs if PROFILE_ENV in s.environment} == {"rb02"}
    with pytest.raises(DefinitionError, match="profile: no SPACE named rb09"):
        read_experiment(body.model_copy(update={"profile": ["rb01", "rb09"]}))


def test_the_spaces_of_one_image_share_its_kept_runtime_and_a_lone_space_does_not() -> None:
    from rune_master.site.bringup import compose_document
    from rune_master.site.resources import space_create_options
    from rune_master.site.shared_runtime import SHARED_RUNTIME_PATHS, is_kept

    exp = read_experiment(ExperimentCreate(
        scenario_text=SCENARIO, definition_text=rune_definition({"rb[01-02]": "local"})))
    names = [s.name for s in exp.definition.spaces]
    asked: list[str] = []

    def image_id(image: str) -> str:
        asked.append(image)
        return "sha256:0123456789abcdef" + image

    specs = {s.space: s for s in plan_spaces(exp, "e1", "t", network_names("e1"), "http://m:1",
                                             {n: "tok" for n in names}, image_id=image_id)}
    assert asked == ["robot:t"], "the id of each shared image looked up once, no other's"
    assert not specs["map_manager"].runtime_id, "the one Map Manager shares with nobody"
    rb01, rb02 = specs["rb01"], specs["rb02"]
    assert rb01.runtime_id == image_id("robot:t")
    assert rb01.shared_runtime == rb02.shared_runtime
    assert set(rb01.shared_runtime) == set(SHARED_RUNTIME_PATHS)
    # named after the image's build, not the experiment: the next run mounts the same copy
    assert all(v.startswith("rune-runtime-0123456789ab-") for v in rb01.shared_runtime.values())
    mounts = {m["Target"]: m for m in space_create_options(rb01)["mounts"]}
    for path, volume in rb01.shared_runtime.items():
        m = mounts[path]
        assert (m["Source"], m["Type"], m["ReadOnly"]) == (volume, "volume", True)
        assert m["VolumeOptions"]["NoCopy"], "filled once, never copied into again"
    assert mounts["/var/log/rune"]["ReadOnly"] is False  # the logs stay the space's own
    doc = compose_document(list(specs.values()), network_names("e1"), "e1")
    assert set(rb01.shared_runtime.values()) <= set(doc["volumes"])
    assert all(is_kept(doc["volumes"][v]["labels"]) for v in rb01.shared_runtime.values())
    assert f"{rb01.shared_runtime['/usr/lib']}:/usr/lib:ro" in doc["services"]["rb02"]["volumes"]
    without = plan_spaces(exp, "e1", "t", network_names("e1"), "http://m:1",
                          {n: "tok" for n in names})
    assert not any(s.runtime_id or s.shared_runtime for s in without), "no ids: no sharing"
