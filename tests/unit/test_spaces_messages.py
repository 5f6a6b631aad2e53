"""Validation of the chapter-5 messages: good ones round-trip, bad ones are named and dropped."""

from __future__ import annotations

import json

import pytest

from runespace.messages import (
    MAX_MESSAGE_BYTES,
    HardwareFrame,
    Hello,
    MapManagerMessage,
    RobotApplicationMessage,
    RobotManagementMessage,
    Settings,
    application,
    decode,
    encode,
    to_map_manager,
    to_robot,
)

TRAJ = [[0.0, 1.0, 2.0], [2.5, 2.0, 2.0]]


@pytest.mark.parametrize("message, adapter", [
    (Settings(id="rb01", radius=1.0, priority=3, source=(0, 0), destination=(5, -5),
              max_velocity=0.5), to_robot),
    (HardwareFrame(step=4, t=1.0, gps=(1, 2), messages=[
        MapManagerMessage(type="detect_neighbourhood", node="robot", id="rb02", ip="10.0.0.3",
                          trajectory=TRAJ),
        MapManagerMessage(type="disappear_neighbourhood", node="robot", id="rb03"),
        MapManagerMessage(type="detect_obstacle", node="obstacle", id="obs1", radius=1.5,
                          trajectory=[[1.0, 3.0, 3.0]]),
        MapManagerMessage(type="management", node="robot", id="rb01", event="arrived")]),
     to_robot),
    (Hello(id="rb01"), to_map_manager),
    (RobotManagementMessage(id="rb01", step=3, trajectory=TRAJ), to_map_manager),
    (RobotManagementMessage(id="rb01", step=3), to_map_manager),
    (RobotApplicationMessage(id="rb01", priority=2, radius=1.0, trajectory=TRAJ, seq=7, step=9),
     application),
])
def test_every_message_round_trips(message, adapter):
    decoded, why = decode(adapter, encode(message))
    assert why is None and decoded == message


def _app(**change) -> bytes:
    body = {"kind": "application", "id": "rb01", "priority": 2, "radius": 1.0,
            "trajectory": TRAJ, "seq": 0, "step": 0, **change}
    return json.dumps(body).encode()


@pytest.mark.parametrize("data, named", [
    (b"\xff\xfe\x00", "Invalid JSON"),
    (b"", "Invalid JSON"),
    (b"[1, 2]", "object"),
    (_app(trajectory=[[1, 0, 0], [0, 1, 1]]), "times must not decrease"),
    (_app(trajectory=[]), "trajectory"),
    (_app(trajectory=[[0, 0]]), "trajectory"),
    (_app(radius=-1), "radius"),
    (_app(seq=-1), "seq"),
    (_app(id="no spaces allowed"), "id"),
    (_app(extra=1), "extra"),
    (_app(kind="settings"), "kind"),
    (b'{"kind":"application","id":"a","priority":1,"radius":1,"trajectory":[[0,0,NaN]],'
     b'"seq":0,"step":0}', "finite"),
    (b"x" * (MAX_MESSAGE_BYTES + 1), "exceeds"),
])
def test_malformed_application_messages_are_refused_with_a_reason(data, named):
    message, why = decode(application, data)
    assert message is None and named in why


@pytest.mark.parametrize("body, named", [
    ({"kind": "hardware", "step": 1, "t": 0.25, "gps": [0, 0],
      "messages": [{"type": "detect_neighbourhood", "node": "robot", "id": "rb2"}]}, "ip"),
    ({"kind": "hardware", "step": 1, "t": 0.25, "gps": [0, 0],
      "messages": [{"type": "detect_neighbourhood", "node": "robot", "id": "rb2",
                    "ip": "10.0.0.300"}]}, "ip"),
    ({"kind": "hardware", "step": 1, "t": 0.25, "gps": [0, 0],
      "messages": [{"type": "detect_obstacle", "node": "obstacle", "id": "o"}]}, "radius"),
    ({"kind": "hardware", "step": 1, "t": 0.25, "gps": [0, 0],
      "messages": [{"type": "teleport", "node": "robot", "id": "rb2"}]}, "type"),
    ({"kind": "hardware", "step": -1, "t": 0.25, "gps": [0, 0]}, "step"),
    ({"kind": "settings", "id": "rb01", "radius": 1, "priority": 1, "source": [0, 0],
      "destination": [1, 1], "max_velocity": 0}, "max_velocity"),
    ({"kind": "report", "id": "rb01", "step": 1}, "kind"),  # a robot's message, not for robots
])
def test_malformed_map_manager_messages_are_refused_with_a_reason(body, named):
    message, why = decode(to_robot, json.dumps(body).encode())
    assert message is None and named in why


def test_a_report_without_trajectory_means_unchanged_and_hello_needs_an_id():
    report, why = decode(to_map_manager, b'{"kind":"report","id":"rb01","step":5}')
    assert why is None and report.trajectory is None
    message, why = decode(to_map_manager, b'{"kind":"hello"}')
    assert message is None and "id" in why
