"""CONDUITs are enforced with real packets: no conduit, no traffic, on both networks.

rb01 and rb02 each have conduits to and from the Map Manager but none to each other. From
inside rb01 (an unprivileged container), UDP datagrams go to rb02 on the management and on the
experiment network, and to the Map Manager on the management network; only the last may arrive.
"""

from __future__ import annotations

import json
from collections import Counter

import pytest
from container_probes import PORT, PYTHON, RECEIVE_LABELLED, SEND_LABELLED, udp_bound
from rune_text import rune_definition, side_by_side
from waiting import wait_for

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow]

SCENARIO = side_by_side(2, "conduits", mode="realtime", time_limit_s=120, length_m=30)

DEFINITION = rune_definition({"rb01": "local", "rb02": "local"}, conduits=())

def test_traffic_without_a_conduit_is_dropped_on_both_networks(master, docker_client):
    client, testbed, _ = master
    exp = client.post("/v1/experiments", json={"scenario_text": SCENARIO,
                                                "definition_text": DEFINITION}).json()["id"]
    client.post(f"/v1/experiments/{exp}/start")
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= 1, 120,
             lambda: client.get(f"/v1/experiments/{exp}").text)
    directory = testbed.get(exp).directory
    name = {s: f"rune-{exp}-{s}" for s in directory}
    containers = {space: docker_client.containers.get(name[space]) for space in name}
    for space in ("rb02", "map_manager"):
        containers[space].exec_run([PYTHON, "-c", RECEIVE_LABELLED], detach=True)
    for space in ("rb02", "map_manager"):
        wait_for(lambda space=space: udp_bound(containers[space], PORT + 100), 30,
                 f"the receiver in {space} to listen")
    targets = ["rb02-management", directory["rb02"].management_ip,
               "rb02-experiment", directory["rb02"].experiment_ip,
               "mm-management", directory["map_manager"].management_ip]
    sent = containers["rb01"].exec_run([PYTHON, "-c", SEND_LABELLED, *targets])
    assert sent.exit_code == 0, sent.output
    # no conduit to rb02 on either network: rb01's own egress refuses every datagram (the
    # CONDUIT table on management, the shaper's table on experiment), so none is in flight
    # that could still arrive at rb02 later
    refused = Counter(line.split()[0] for line in sent.output.decode().splitlines()
                      if "Operation not permitted" in line)
    assert refused == {"rb02-management": 20, "rb02-experiment": 20}, sent.output.decode()

    def received(space: str) -> list[str]:
        out = containers[space].exec_run(["cat", "/tmp/received"])
        return out.output.decode().split() if out.exit_code == 0 else []

    # the conduit carries the Map Manager's (the unshaped management network may drop a few)
    wait_for(lambda: received("map_manager").count("mm-management") >= 15, 30,
             lambda: f"the Map Manager to receive rb01's datagrams: {received('map_manager')}")
    assert received("rb02") == [], json.dumps(received("rb02"))
    assert client.get(f"/v1/experiments/{exp}").json()["state"] == "running"
