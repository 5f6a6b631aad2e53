"""The scenario's ``network:`` section: the medium, forwarding robots, routing, watched flows.

What a researcher writes, what the master makes of it (the shaper it picks, the containers'
capabilities and settings), and the results' flows from the robots' step lines.
"""

from __future__ import annotations

import socket

import pytest
from fakes import FakeRuntime
from rune_text import rune_definition

from robot.flows import FlowProbes
from rune_master.control.api_models import ExperimentCreate
from rune_master.control.inputs import InputRefused
from rune_master.control.testbed import Testbed, read_experiment
from rune_master.definitions import DefinitionError
from rune_master.definitions.scenario import parse_scenario
from rune_master.results.summary import flow_series, flow_summary, hello_summary
from rune_master.site.bringup import network_names, plan_spaces
from rune_master.site.resources import space_create_options
from rune_master.site.swarm.services import space_service_options, stack_document
from runespace.scenario import Flow, Scenario

BASE = """\
name: t
environment: {preset: indoor}
mode: realtime
robots:
  - {id: rb01, priority: 1, source: [0, 0], destination: [10, 0]}
  - {id: rb02, priority: 2, source: [0, 5], destination: [10, 5]}
  - {id: gs, priority: 3, source: [0, 10], destination: [10, 10]}
"""

MANET = BASE + """\
network:
  medium: per_receiver
  forwarding: ["rb*"]
  routing: babel
  flows:
    - {from: rb01, to: gs}
"""


def test_the_section_resolves_globs_and_survives_the_wire() -> None:
    scenario = parse_scenario(MANET, "s.yaml")
    assert scenario.network.per_receiver
    assert scenario.network.forwarding == ("rb01", "rb02")
    assert scenario.network.flows == (Flow("rb01", "gs"),)
    assert Scenario.from_json(scenario.to_json()) == scenario  # what the spaces get


def test_without_the_section_the_network_is_the_thesis_one() -> None:
    network = parse_scenario(BASE, "s.yaml").network
    assert not network.per_receiver and network.forwarding == () and network.routing == "none"


@pytest.mark.parametrize(("section", "where", "message"), [
    ("network:\n  forwarding: [rb01]\n", "s.yaml:9:3",
     "forwarding robots and routing need medium: per_receiver"),
    ("network:\n  medium: per_receiver\n  forwarding: [zz*]\n", "s.yaml:10:16",
     "'zz*' names no robot"),
    ("network:\n  medium: per_receiver\n  routing: babel\n", "s.yaml:10:12",
     "network.forwarding names none"),
    ("network:\n  flows:\n    - {from: rb01, to: rb09}\n", "s.yaml:10:24", "no robot 'rb09'"),
    ("network:\n  medium: everywhere\n", "s.yaml:9:11", "per_sender"),
])
def test_a_bad_section_names_the_file_line_and_field(section: str, where: str,
                                                     message: str) -> None:
    with pytest.raises(DefinitionError) as caught:
        parse_scenario(BASE + section, "s.yaml")
    text = str(caught.value)
    assert where in text and message in text, text


def test_routing_needs_real_time() -> None:
    with pytest.raises(DefinitionError, match="mode must be realtime"):
        parse_scenario(MANET.replace("mode: realtime", "mode: fast"), "s.yaml")


def experiment(scenario: str):
    return read_experiment(ExperimentCreate(
        scenario_text=scenario, definition_text=rune_definition({"rb[01-02]": "local",
                                                                  "gs": "local"})))


def test_a_forwarding_robot_gets_net_admin_and_forwarding_and_nothing_more() -> None:
    exp = experiment(MANET)
    names = [s.name for s in exp.definition.spaces]
    specs = {s.space: s for s in plan_spaces(exp, "e1", "t", network_names("e1"), "http://m:1",
                                             {n: "tok" for n in names})}
    router, station, mm = (space_create_options(specs[n]) for n in ("rb01", "gs", "map_manager"))
    assert router["cap_add"] == ["NET_ADMIN"] and router["cap_drop"] == ["ALL"]
    assert router["privileged"] is False
    assert router["sysctls"]["net.ipv4.ip_forward"] == "1"
    assert router["sysctls"]["net.ipv4.conf.all.send_redirects"] == "0"
    assert "cap_add" not in station and "net.ipv4.ip_forward" not in station["sysctls"]
    assert station["sysctls"]["net.ipv6.conf.all.disable_ipv6"] == "0"  # link-local IPv6
    assert "cap_add" not in mm and "sysctls" not in mm
    # on a swarm the same envelope: each space's service, and the stack file that shows it
    services = {n: space_service_options(specs[n], "node2") for n in ("rb01", "gs", "map_manager")}
    for name, container in (("rb01", router), ("gs", station), ("map_manager", mm)):
        assert services[name].get("cap_add") == container.get("cap_add")
        assert services[name].get("sysctls") == container.get("sysctls")
        assert services[name]["cap_drop"] == ["ALL"]
    stack = stack_document(list(specs.values()), {n: "node2" for n in specs}, {}, 1450,
                           "rune-master:t", "/var/run/docker.sock", "e1")["services"]
    assert stack["rb01"]["cap_add"] == ["NET_ADMIN"] and stack["rb01"]["sysctls"] == \
        router["sysctls"]
    assert "cap_add" not in stack["map_manager"]


def test_the_per_receiver_medium_picks_its_shaper_and_refuses_a_sender_side_one(tmp_path) -> None:
    testbed = Testbed(FakeRuntime(), "t", tmp_path)
    definition = rune_definition({"rb[01-02]": "local", "gs": "local"})
    run = testbed.create(ExperimentCreate(scenario_text=MANET, definition_text=definition))
    assert run.settings.shaper_backend == "medium"
    with pytest.raises(InputRefused, match="per-receiver medium"):
        testbed.create(ExperimentCreate(scenario_text=MANET, definition_text=definition,
                                        shaper="nfqueue"))


def test_flow_probes_carry_their_step_delay_and_hops() -> None:
    logged: list = []
    rx = FlowProbes("gs", "127.0.0.1", [Flow("rb01", "gs")], {}, lambda *a, **k: logged.append(a),
                    port=0)
    port = rx.sock.getsockname()[1]
    tx = FlowProbes("rb01", "127.0.0.1", [Flow("rb01", "gs")], {"gs": "127.0.0.1"},
                    lambda *a, **k: None, port=0)
    tx.port = port
    try:
        assert tx.send(7) == ["rb01>gs"]
        rx.sock.setblocking(True)
        rx.sock.settimeout(2)
        first = rx.sock.recvmsg(64, 64)  # wait for it, then put it back through drain
        rx.sock.setblocking(False)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.sendto(first[0], ("127.0.0.1", port))
            raw.sendto(b"junk", ("127.0.0.1", port))
        got = []
        while len(got) < 1 or not logged:
            got += rx.drain()
        name, step, delay_ms, hops = got[0]
        assert (name, step) == ("rb01>gs", 7) and delay_ms >= 0
        assert hops == 1  # no router between (the raw socket's TTL is 64 too)
        assert logged[0][0] == "flow_malformed"
    finally:
        rx.close()
        tx.close()


def test_the_results_count_each_flows_delivery_delay_and_hops() -> None:
    scenario = {"network": {"flows": [{"source": "rb01", "destination": "gs"}]}}
    robots = {
        "rb01": [{"event": "step", "step": k, "flow_sent": ["rb01>gs"]} for k in range(4)],
        "gs": [{"event": "step", "step": 1, "flow_received": [["rb01>gs", 0, 4.0, 3]]},
               {"event": "step", "step": 3, "flow_received": [["rb01>gs", 2, 2.0, 1],
                                                              ["other>gs", 2, 9.0, 1]]}],
    }
    series = flow_series(scenario, robots)
    assert series["rb01>gs"]["received"] == {0: (4.0, 3), 2: (2.0, 1)}
    summary = flow_summary(series)["rb01>gs"]
    assert summary["sent"] == 4 and summary["received"] == 2 and summary["delivery"] == 0.5
    assert summary["hops"] == {"1": 1, "3": 1} and summary["relayed"] == 1
    assert summary["delay_ms"]["max"] == 4.0


def test_hellos_need_the_per_receiver_medium() -> None:
    with pytest.raises(DefinitionError, match="broadcast reaches its receivers only"):
        parse_scenario(BASE + "network:\n  hello_hz: 1\n", "s.yaml")
    assert parse_scenario(BASE + "network:\n  medium: per_receiver\n  hello_hz: 1\n",
                          "s.yaml").network.hello_hz == 1.0


def test_the_watched_pairs_hellos_are_set_against_the_models_loss() -> None:
    master = [{"event": "link_watch", "src": "rb01", "dst": "gs"},
              *({"event": "step", "step": k,
                 "link": {"loss": 0.5 if k < 2 else 0.0, "linked": k != 3}} for k in range(4))]
    robots = {"rb01": [{"event": "step", "step": k, "hello_sent": 1} for k in range(4)],
              "gs": [{"event": "step", "step": 2, "hello_heard": {"rb01": 1, "rb02": 1}},
                     {"event": "step", "step": 3, "hello_heard": {"rb01": 1}}]}
    summary = hello_summary(master, robots)
    assert summary["sent"] == 4 and summary["heard"] == 3
    # steps 0 and 1 at loss 0.5, step 2 at 0, step 3 cut: 0.5 + 0.5 + 1 expected
    assert summary["watched"] == {"src": "rb01", "dst": "gs", "sent": 4, "expected": 2.0,
                                  "heard": 2, "err_pct": 0.0}
    assert hello_summary(master, {"gs": []}) is None


def test_the_forwarding_patterns_are_bounded() -> None:
    many = ", ".join(f"rb{i}*" for i in range(257))
    with pytest.raises(DefinitionError, match=r"network\.forwarding"):
        parse_scenario(BASE + f"network:\n  medium: per_receiver\n  forwarding: [{many}]\n",
                       "s.yaml")
    with pytest.raises(DefinitionError, match=r"s\.yaml:10:\d+"):
        parse_scenario(BASE + "network:\n  medium: per_receiver\n  forwarding: ['"
                       + "*" * 65 + "']\n", "s.yaml")
