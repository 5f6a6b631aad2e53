"""A log that cannot be collected is an error in the results, never an empty log.

Across a swarm whose agents reached another engine than their node's, every space's log was
lost, and the run said "every robot arrived", exited 0, and its summary said 0 of 10 arrived.
Here: the copy says which logs it lacks and why; a run whose live spaces left none fails,
naming them; the summary says which logs are missing and leaves what they held unknown; and
an agent that does not see its node's spaces fails the bring-up naming the node and socket.
"""

from __future__ import annotations

import asyncio
import io
import json
import shutil
import tarfile
from pathlib import Path

import docker
import pytest
from fakes import FakeRuntime
from test_experiment_run import Endpoint, make_run, run_to_the_end
from test_results_summary import polyline_plan, write_folder

from rune_master.results import summarize
from rune_master.results.files import load_run
from rune_master.site.logcopy import LogCopy
from rune_master.site.swarm.agent import Agent


def _tar(names: list[str]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name in names:
            info = tarfile.TarInfo(name)
            if name.endswith("/"):
                info.type = tarfile.DIRTYPE
                tar.addfile(info)
            else:
                info.size = 2
                tar.addfile(info, io.BytesIO(b"{}"))
    return buf.getvalue()


def test_the_copy_says_which_logs_it_lacks_and_why(tmp_path: Path) -> None:
    archives = {"rb01": _tar(["rune/rb01.jsonl"]), "rb02": None, "rb03": _tar(["rune/"])}
    copy = LogCopy(tmp_path, archives.get, known={"rb04": "node node3 lost: crashed"})
    copy.finish(["rb01", "rb02", "rb03", "rb04"])
    assert (tmp_path / "rb01" / "rb01.jsonl").exists()
    assert copy.missing == {"rb02": "no log archive: its container is gone",
                            "rb03": "its log folder held no file",
                            "rb04": "node node3 lost: crashed"}


class _EngineWithoutLogs(FakeRuntime):
    """An engine that runs rb02 but has no archive of its logs at the end."""

    def archive(self, container: str, path: str) -> bytes | None:
        data = super().archive(container, path)
        return None if container.endswith("-rb02") else data


def test_a_run_whose_live_space_left_no_log_fails_naming_it(tmp_path: Path) -> None:
    run = make_run(tmp_path, _EngineWithoutLogs())
    asyncio.run(run_to_the_end(run, Endpoint()))
    assert run.state == "failed"
    assert run.why.startswith("logs: LogsMissing: 1 of 4 spaces left no log: rb02 (no log "
                              "archive: its container is gone) (the run: "), run.why
    meta = json.loads((run.folder / "run.json").read_text())
    assert meta["state"] == "failed" and meta["why"] == run.why
    assert meta["logs_missing"] == {"rb02": "no log archive: its container is gone"}
    events = [json.loads(line) for line in (run.logs_path / "master.jsonl").read_text()
              .splitlines()]
    assert {"rb02"} == set(next(e for e in events if e["event"] == "logs_missing")["spaces"])


def test_every_log_there_ends_the_run_as_it_ended(tmp_path: Path) -> None:
    run = make_run(tmp_path, FakeRuntime())
    asyncio.run(run_to_the_end(run, Endpoint()))
    assert run.state == "stopped", run.why
    assert "logs_missing" not in json.loads((run.folder / "run.json").read_text())


def _folder(tmp_path: Path) -> Path:
    folder = tmp_path / "run"
    plans = {"rb01": polyline_plan((0, 0), [0], [2.0]), "rb02": polyline_plan((0, 5), [0], [2.0])}
    write_folder(folder, plans)
    return folder


def test_a_summary_without_a_robots_log_says_so(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    shutil.rmtree(folder / "logs" / "e0test" / "rb02")
    s = summarize(load_run(folder))
    assert list(s["logs_missing"]) == ["rb02"]
    assert s["logs_missing"]["rb02"].startswith("no rb02.jsonl below ")
    rows = {r["id"]: r for r in s["robots"]}
    assert rows["rb01"]["log"] and not rows["rb02"]["log"]
    assert s["arrived"] == 2  # arrivals are the Map Manager's: still known


def test_without_the_map_managers_log_arrivals_and_collisions_are_unknown_not_zero(
        tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    shutil.rmtree(folder / "logs" / "e0test" / "map_manager")
    run = json.loads((folder / "run.json").read_text())
    run["logs_missing"] = {"map_manager": "node node1: no container 3f2a on the engine at x"}
    (folder / "run.json").write_text(json.dumps(run))
    s = summarize(load_run(folder))
    assert s["arrived"] is None and s["collisions"] is None
    assert s["logs_missing"] == {"map_manager": "node node1: no container 3f2a on the engine "
                                                "at x"}


class _Containers:
    def __init__(self, pids: dict[str, int]) -> None:
        self.pids = pids

    def get(self, container: str):
        if container not in self.pids:
            raise docker.errors.NotFound(f"no container {container}")
        return type("C", (), {"attrs": {"State": {"Pid": self.pids[container]}}})()


class _Engine:
    def __init__(self, pids: dict[str, int]) -> None:
        self.containers = _Containers(pids)


def test_an_agent_that_does_not_see_its_spaces_says_node_and_socket(monkeypatch) -> None:
    monkeypatch.setenv("RUNE_NODE_SOCKET", "/run/rune-cluster/node2.sock")
    spaces = [{"name": "rb01", "container": "c1", "pid": 101},
              {"name": "rb02", "container": "c2", "pid": 102}]
    seen = Agent(None, "node2", _Engine({"c1": 101, "c2": 102}), "10.0.0.1")  # type: ignore
    seen._check_engine(spaces)
    # another engine: one container it lacks, one of the same id with another process
    other = Agent(None, "node2", _Engine({"c2": 999}), "10.0.0.1")  # type: ignore
    with pytest.raises(RuntimeError) as e:
        other._check_engine(spaces)
    assert str(e.value) == (
        "the engine at /run/rune-cluster/node2.sock has no container of rb01, rb02, which the "
        "swarm runs on node node2: the agent reaches another engine than its node's (set "
        "RUNE_NODE_SOCKET on the master to the nodes' engine socket)")
