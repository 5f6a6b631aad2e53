"""The live Foxglove server: a client speaking Foxglove's WebSocket protocol sees the file's
channels, gets a SceneUpdate for every step it is subscribed for, and a client that goes away,
or never reads, does not hold a step up."""

from __future__ import annotations

import asyncio
import socket
import time

import jsonschema
import pytest
from foxglove_support import FoxgloveClient
from polling import wait_for
from view_support import THREE, moving_world, scenario_of

from rune_master.view.foxglove import messages as fm
from rune_master.view.foxglove.live import FoxgloveLive
from rune_master.view.live import LiveView

STEPS = 40


@pytest.fixture()
def live():
    scenario = scenario_of(THREE)
    view = LiveView(scenario)
    server = FoxgloveLive(view.scene, 0, name="test")
    yield view, server
    server.close()


def _outward_address() -> str:
    """An address of this machine that is not loopback (the one its default route uses)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect(("192.0.2.1", 9))  # a UDP connect sends nothing; it picks the source
        address = s.getsockname()[0]
    assert not address.startswith("127."), address
    return address


def _step(view: LiveView, server: FoxgloveLive, k: int, world, matrix) -> float:
    """One step as the run feeds it (its step event, then the observe); how long it took."""
    t = k * view.scene.step_s
    started = time.perf_counter()
    server.event({"event": "step", "step": k, "t": t, "overrun": k == 2, "late": 0,
                  "live": 4, "arrived": 0, "link": {"loss": 0.1, "delay_ms": 2.0,
                                                    "jitter_ms": 0.5, "bandwidth_bps": 5e6,
                                                    "linked": True}})
    view.observe(k, t, world, matrix)
    server.step(view.current, world)
    return time.perf_counter() - started


async def _subscribed(server: FoxgloveLive, *topics: str, timeout_s: float = 10.0) -> None:
    """Until the server's thread has the subscriptions (each channel has a sink): a loaded
    machine once took longer than a fixed 0.3 s, and the first steps went to nobody."""
    async with asyncio.timeout(timeout_s):
        while not all(server._channel(t).has_sinks() for t in topics):
            await asyncio.sleep(0.01)


def test_a_client_gets_every_step_on_the_files_channels(live) -> None:
    asyncio.run(_gets_every_step(*live))


async def _gets_every_step(view: LiveView, server: FoxgloveLive) -> None:
    assert server.port > 0
    with pytest.raises(OSError):  # 127.0.0.1 only: not on the machine's other addresses
        socket.create_connection((_outward_address(), server.port), timeout=1).close()
    client = await FoxgloveClient.connect(server.port)
    await client.advertised(set(fm.CHANNELS))
    assert {t: c["schemaName"] for t, c in client.channels.items()} == fm.CHANNELS
    assert all(c["encoding"] == "json" for c in client.channels.values())
    server.event({"event": "link_watch", "src": "rb01", "dst": "rb02"})
    await client.subscribe("/scene", "/timing", "/deltaq", "/faults")
    await _subscribed(server, "/scene", "/timing", "/deltaq", "/faults")
    world = list(moving_world(scenario_of(THREE), STEPS))
    for k, (report, matrix) in enumerate(world):
        if k == 5:
            report = report.model_copy(
                update={"plans": {"rb02": [(1.25, 0.0, 5.0), (60.0, 30.0, 5.0)]}})
        _step(view, server, k, report, matrix)
        if k == 6:
            server.event({"event": "fault", "fault": "f1", "outcome": "applied",
                          "description": "isolate rb02", "step": 6})
        await asyncio.sleep(0)
    await client.until("/scene", STEPS, 10.0)
    await client.until("/faults", 1, 10.0)
    scenes = client.received["/scene"]
    assert [t for t, _ in scenes] == [fm.ns(k * view.scene.step_s) for k in range(STEPS)]
    validate = jsonschema.Draft202012Validator(fm.schema("foxglove.SceneUpdate")).validate
    for k, (_, msg) in enumerate(scenes):
        validate(msg)
        (rb01,) = [e for e in msg["entities"] if e["id"] == "robot/rb01"]
        x = rb01["cylinders"][0]["pose"]["position"]["x"]
        # in whole cm, as the live view draws it
        assert x == pytest.approx(world[k][0].positions["rb01"][0], abs=0.0051)
    await client.until("/timing", STEPS, 10.0)
    assert [m["overruns"] for _, m in client.received["/timing"]][:4] == [0, 0, 1, 1]
    assert client.received["/deltaq"][0][1]["src"] == "rb01"
    assert client.received["/faults"][0][1]["message"].startswith("fault f1 applied")
    # a plan's channel is advertised when its robot first has one
    await client.advertised({"/plans/rb02"})
    assert client.channels["/plans/rb02"]["schemaName"] == "foxglove.PosesInFrame"
    await client.close()


def test_a_client_that_vanishes_or_never_reads_holds_no_step_up(live) -> None:
    asyncio.run(_holds_no_step_up(*live))


async def _holds_no_step_up(view: LiveView, server: FoxgloveLive) -> None:
    world = list(moving_world(scenario_of(THREE), 4 * STEPS))
    reader = await FoxgloveClient.connect(server.port)
    stuck = await FoxgloveClient.connect(server.port)  # subscribes, then never reads again
    gone = await FoxgloveClient.connect(server.port)
    for c in (reader, stuck, gone):
        await c.advertised({"/scene"})
        await c.subscribe("/scene")
    await asyncio.sleep(0.3)
    took = []
    for k, (report, matrix) in enumerate(world):
        if k == STEPS:
            gone.ws.transport.abort()  # the client goes away without a close handshake
        took.append(_step(view, server, k, report, matrix))
        await asyncio.sleep(0)
    await reader.until("/scene", len(world), 15.0)
    assert len(reader.received["/scene"]) == len(world)
    assert max(took) < 0.25, max(took)  # handed to the SDK's threads, never waited for
    assert server.steps == len(world)
    await reader.close()


def test_no_client_costs_no_scene(live) -> None:
    view, server = live
    for k, (report, matrix) in enumerate(moving_world(scenario_of(THREE), 5)):
        _step(view, server, k, report, matrix)
    assert server.steps == 5
    assert server.sent == 5 * 1  # the timing only (no watch yet, nobody on /scene)


def test_the_api_takes_mcap_and_a_foxglove_port_in_range() -> None:
    from pydantic import ValidationError

    from rune_master.control.api_models import ExperimentCreate

    body = {"scenario_text": "x", "definition_text": "y"}
    made = ExperimentCreate(**body)
    assert made.mcap is False and made.foxglove_port is None
    made = ExperimentCreate(**body, mcap=True, foxglove_port=8765)
    assert made.mcap is True and made.foxglove_port == 8765
    for port in (80, 0, 65_536, "8765x"):
        with pytest.raises(ValidationError, match="foxglove_port"):
            ExperimentCreate(**body, foxglove_port=port)
    doc = ExperimentCreate.model_json_schema()["properties"]["foxglove_port"]
    assert "127.0.0.1" in doc["description"]


def test_a_port_in_use_is_an_error_at_start(live) -> None:
    _, server = live
    with pytest.raises(Exception, match=r"(?i)address|in use|bind"):
        FoxgloveLive(server.scene, server.port)


def _bindable(port: int) -> bool:
    try:
        with socket.create_server(("127.0.0.1", port)):
            return True
    except OSError:
        return False


def test_a_call_that_fails_stops_the_server_once_and_the_later_calls_do_nothing() -> None:
    view = LiveView(scenario_of(THREE))
    failures: list[str] = []
    server = FoxgloveLive(view.scene, 0, name="test", on_failure=failures.append)
    port = server.port
    try:
        server.event({"event": "step", "t": "not a time", "step": 1})  # float() raises
        assert server.closed and len(failures) == 1 and "ValueError" in failures[0]
        server.event({"event": "step", "t": "not a time", "step": 2})
        server.event({"event": "fault", "what": "kill"})
        assert failures == failures[:1]  # said once; the port is free again (the SDK's stop
        # lets its listener go on its own thread, a moment later)
        wait_for(lambda: _bindable(port), 5.0, f"port {port} free after the server stopped")
    finally:
        server.close()
