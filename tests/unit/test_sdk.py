"""The SDK (runespace.sdk): a Robot's initialize / iteration / finalize driven by the real
protocol, over real sockets on 127.0.0.1: the master's space endpoint and barrier in a thread,
the Map Manager's own ManagementServer in another; and the SDK's wheel, built and imported
without the rest of the project."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import sysconfig
import threading
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from mapmanager.management import ManagementServer
from rune_master.step.barrier import StepBarrier
from rune_master.step.space_endpoint import SpaceEndpoint
from runespace.barrier_client import SpaceIdentity
from runespace.logs import read_jsonl
from runespace.messages import HardwareFrame, MapManagerMessage, Settings, encode
from runespace.protocol import SpaceAddress, SpaceConfig
from runespace.sdk import Robot, Step, serve

ROOT = Path(__file__).resolve().parents[2]
SETTINGS = Settings(id="rb01", radius=1.0, priority=3, source=(0.0, 0.0),
                    destination=(4.0, 0.0), max_velocity=0.5)
STEPS = 4


class _Run:
    """The master's side for one robot: the token, the barrier, the configuration."""

    def __init__(self, mm_port: int) -> None:
        self.barrier = StepBarrier(["rb01"])
        self.ready = asyncio.Event()
        self.ready.set()
        self.mm_port = mm_port

    def config_for(self, space: str) -> SpaceConfig:
        return SpaceConfig(experiment="e1", space=space, kind="robot", step_s=0.25, directory=[
            SpaceAddress(name="mm", kind="map_manager", management_ip="127.0.0.1"),
            SpaceAddress(name="rb01", kind="robot", management_ip="127.0.0.1",
                         experiment_ip="127.0.0.1")], scenario={"name": "t"})


class Recorder(Robot):
    """A robot that plans once and notes what the SDK hands it."""

    def initialize(self) -> None:
        self.calls: list[tuple] = [("initialize", self.settings.id, self.settings.priority)]

    def iteration(self, step: Step) -> list[list[float]] | None:
        self.calls.append(("iteration", step.k, step.t, step.gps,
                           [m.type for m in step.messages], sorted(self.neighbours)))
        self.state = "moving"
        return [[step.t, *step.gps], [step.t + 8.0, 4.0, 0.0]] if step.k == 0 else None

    def finalize(self, why: str) -> None:
        self.calls.append(("finalize", why))


def test_a_robot_gets_initialize_each_steps_frame_and_finalize(tmp_path) -> None:
    logs: list[tuple[str, dict]] = []
    mm = ManagementServer("127.0.0.1", 0, {"rb01": SETTINGS},
                          lambda e, **k: logs.append((e, k)))
    mm_port = mm.listener.getsockname()[1]
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()

    def call(make):
        return asyncio.run_coroutine_threadsafe(make(), loop).result(10)

    async def make_run() -> _Run:
        return _Run(mm_port)

    run = call(make_run)
    server = call(lambda: SpaceEndpoint({"tok": (run, "rb01")}.get).serve("127.0.0.1", 0))
    url = f"http://127.0.0.1:{server.sockets[0].getsockname()[1]}"
    robot = Recorder()
    reports = []
    try:
        with ThreadPoolExecutor(1) as pool:
            done = pool.submit(serve, robot, SpaceIdentity(url, "rb01", "tok"),
                               management_port=mm_port, application_port=0,
                               log_dir=tmp_path)
            assert mm.accept_all(10.0) == []
            for k in range(STEPS):
                call(lambda k=k: run.barrier.gather(k, 10.0))
                loop.call_soon_threadsafe(run.barrier.release, k, k * 0.25, 0.25)
                news = [MapManagerMessage(type="detect_neighbourhood", node="robot", id="rb02",
                                          ip="127.0.0.2")] if k == 1 else []
                mm.send("rb01", encode(HardwareFrame(step=k, t=k * 0.25, gps=(k * 0.125, 0.0),
                                                     messages=news)))
                got, late = mm.collect(k, 10.0)
                assert late == []
                reports += got
            call(lambda: run.barrier.gather(STEPS, 10.0))
            mm.close()  # as at the end of a run: the Map Manager is stopped first
            loop.call_soon_threadsafe(run.barrier.stop, "time limit of 1 s reached")
            assert done.result(10) == 0
    finally:
        mm.close()
        server.close()
        loop.call_soon_threadsafe(loop.stop)
    assert robot.calls == [
        ("initialize", "rb01", 3),
        ("iteration", 0, 0.0, (0.0, 0.0), [], []),
        ("iteration", 1, 0.25, (0.125, 0.0), ["detect_neighbourhood"], ["rb02"]),
        ("iteration", 2, 0.5, (0.25, 0.0), [], ["rb02"]),
        ("iteration", 3, 0.75, (0.375, 0.0), [], ["rb02"]),
        ("finalize", "time limit of 1 s reached")]
    assert [(r.step, r.trajectory) for r in reports] == [
        (0, [(0.0, 0.0, 0.0), (8.0, 4.0, 0.0)]), (1, None), (2, None), (3, None)]
    lines = read_jsonl(tmp_path / "rb01.jsonl")
    steps = [line for line in lines if line["event"] == "step"]
    assert [(s["step"], s["position"], s["state"]) for s in steps] == [
        (k, [k * 0.125, 0.0], "moving") for k in range(STEPS)]
    assert lines[-1]["event"] == "stopped" and lines[-1]["step"] == STEPS


@pytest.mark.slow
def test_the_sdk_wheel_holds_runespace_alone_and_imports_without_the_project(tmp_path) -> None:
    """``make sdk``'s wheel: every module of runespace, nothing of the master or the spaces,
    the dependencies it imports; unpacked beside the third-party packages only (no project
    on the path), its SDK and protocol import and speak version 1."""
    sys.path.insert(0, str(ROOT / "images"))
    try:
        import build as images_build
    finally:
        sys.path.pop(0)
    wheel = images_build.build_sdk(sys.executable, "9.8.7", tmp_path / "dist")
    assert wheel.name == "rune_space-9.8.7-py3-none-any.whl"
    names = zipfile.ZipFile(wheel).namelist()
    packages = {n.split("/")[0] for n in names}
    assert packages == {"runespace", "rune_space-9.8.7.dist-info"}
    shipped = {n for n in names if n.startswith("runespace/")}
    assert shipped == {f"runespace/{p.name}" for p in (ROOT / images_build.SDK_PACKAGE).glob(
        "*.py")}
    metadata = zipfile.ZipFile(wheel).read("rune_space-9.8.7.dist-info/METADATA").decode()
    requires = {line.split(":", 1)[1].split(">")[0].strip()
                for line in metadata.splitlines() if line.startswith("Requires-Dist:")}
    assert requires == set(images_build.SDK_REQUIRES)
    unpacked = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(unpacked)
    code = ("import sys; sys.path[:0] = sys.argv[1:3]\n"
            "import runespace.sdk, runespace.protocol as p\n"
            "assert runespace.sdk.__file__.startswith(sys.argv[1]), runespace.sdk.__file__\n"
            "for name in ('rune_master', 'robot', 'mapmanager', 'channel'):\n"
            "    try:\n        __import__(name)\n    except ImportError:\n        continue\n"
            "    raise SystemExit(f'{name} importable')\n"
            "print(json.dumps(p.PROTOCOL_VERSION))")
    done = subprocess.run([sys.executable, "-S", "-c", "import json\n" + code, str(unpacked),
                           sysconfig.get_paths()["purelib"]], capture_output=True, text=True,
                          timeout=60, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == 1
