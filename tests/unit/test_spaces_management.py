"""The Map Manager's management server over loopback TCP: hello and settings, per-step reports,
and malformed or unexpected lines logged and dropped without losing the connection."""

from __future__ import annotations

import json
import socket
import threading

import pytest

from mapmanager.management import ManagementServer
from runespace.messages import Settings

SETTINGS = {r: Settings(id=r, radius=1.0, priority=i, source=(0, i), destination=(9, i),
                        max_velocity=0.5) for i, r in enumerate(("rb01", "rb02"))}


@pytest.fixture()
def server():
    logs: list[tuple[str, dict]] = []
    srv = ManagementServer("127.0.0.1", 0, SETTINGS, lambda e, **k: logs.append((e, k)))
    yield srv, srv.listener.getsockname()[1], logs
    srv.close()


def _hello(robot: str, **fields) -> bytes:
    return json.dumps({"kind": "hello", "id": robot, "protocol": 1, **fields}).encode() + b"\n"


def _connect(port: int, hello: bytes) -> tuple[socket.socket, object]:
    sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    sock.sendall(hello)
    return sock, sock.makefile("rb")


def test_robots_get_their_settings_and_reports_close_the_step(server):
    srv, port, logs = server
    clients = {}
    accept = threading.Thread(target=srv.accept_all, args=(5.0,))
    accept.start()
    for rid in SETTINGS:
        clients[rid] = _connect(port, _hello(rid))
    accept.join()
    assert sorted(srv.robots) == ["rb01", "rb02"]
    for rid, (_, reader) in clients.items():
        assert json.loads(reader.readline())["id"] == rid
    sock1, _ = clients["rb01"]
    sock2, _ = clients["rb02"]
    sock1.sendall(b"\x00 not json\n" + b'{"kind":"report","id":"rb02","step":0}\n'
                  + b'{"kind":"report","id":"rb01","step":0,"trajectory":[[0,0,0],[2,1,0]]}\n')
    sock2.sendall(b'{"kind":"report","id":"rb02","step":0}\n')
    reports, late = srv.collect(0, 5.0)
    assert late == [] and sorted((r.id, r.trajectory is None) for r in reports) == [
        ("rb01", False), ("rb02", True)]
    dropped = [k["reason"] for e, k in logs if e == "dropped"]
    assert len(dropped) == 2 and "rb02" in dropped[1], dropped
    assert srv.send("rb01", b'{"kind":"hardware"}')  # the connection survived the garbage


def test_unknown_robot_is_refused_and_a_silent_one_is_reported_late(server):
    srv, port, logs = server
    accept = threading.Thread(target=srv.accept_all, args=(1.0,))
    accept.start()
    _intruder, reader = _connect(port, _hello("rb99"))
    good, good_reader = _connect(port, _hello("rb01"))
    accept.join()
    assert reader.readline() == b"", "the intruder's connection is closed"
    assert list(srv.robots) == ["rb01"]
    assert any(e == "dropped" and "rb99" in k["reason"] for e, k in logs)
    reports, late = srv.collect(3, 0.2)
    assert reports == [] and late == ["rb01"]
    good_reader.close()
    good.close()  # the makefile holds the socket open until it is closed too
    reports, late = srv.collect(4, 1.0)
    assert late == [] and "rb01" not in srv.robots, "a closed connection is not waited for"


@pytest.mark.parametrize(("hello", "said"), [
    (_hello("rb01", protocol=2), "2"), (b'{"kind":"hello","id":"rb01"}\n', "(none stated)")])
def test_a_robot_of_another_protocol_version_is_refused_with_both_versions(server, hello, said):
    srv, port, logs = server
    sock, reader = _connect(port, hello)
    good, good_reader = _connect(port, _hello("rb02"))
    assert srv.accept_all(1.0) == ["rb01"]  # refused: never connected
    assert reader.readline() == b""  # closed, no settings
    settings = json.loads(good_reader.readline())
    assert settings["id"] == "rb02" and settings["protocol"] == 1
    (refused,) = [k for e, k in logs if e == "refused"]
    assert refused["reason"] == f"speaks space protocol {said}; the Map Manager speaks 1"
    sock.close()
    good.close()


def test_a_malformed_report_makes_its_robot_faulty_with_what_it_sent_and_the_step(server):
    srv, port, logs = server
    clients = {rid: _connect(port, _hello(rid)) for rid in SETTINGS}
    assert srv.accept_all(5.0) == []
    for _sock, reader in clients.values():
        reader.readline()
    clients["rb01"][0].sendall(b'{"kind":"report","id":"rb01","step":2,"trajectory":[[1,0,0],'
                               b'[0,1,1]]}\n')
    clients["rb02"][0].sendall(b'{"kind":"report","id":"rb01","step":2}\n')
    srv.collect(2, 0.3)
    faulty = srv.take_faulty()
    assert faulty["rb01"].startswith("step 2: sent '{\"kind\":\"report\",\"id\":\"rb01\"")
    assert "trajectory: Value error, trajectory waypoint times must not decrease" in \
        faulty["rb01"] and faulty["rb01"].endswith("expected a report (Table 5.2)")
    assert faulty["rb02"] == "step 2: sent a report for 'rb01'; expected its own ('rb02')"
    assert srv.take_faulty() == {}  # taken once
    assert [k["step"] for e, k in logs if e == "faulty"] == [2, 2]
    for sock, reader in clients.values():
        reader.close()
        sock.close()


def test_a_robot_silent_for_three_steps_in_a_row_is_faulty(server):
    srv, port, _ = server
    clients = {rid: _connect(port, _hello(rid)) for rid in SETTINGS}
    assert srv.accept_all(5.0) == []
    for step in range(4):
        if step != 1:  # rb01 misses one step; rb02 never reports
            clients["rb01"][0].sendall(b'{"kind":"report","id":"rb01","step":%d}\n' % step)
        srv.collect(step, 0.2)
        faulty = srv.take_faulty()
        assert faulty == ({"rb02": "step 2: no report for 3 steps in a row (steps 0-2); "
                                   "expected one report per step"} if step == 2 else {})
    for sock, reader in clients.values():
        reader.close()
        sock.close()
