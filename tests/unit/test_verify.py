"""``rune verify``'s finders on a fake /proc and fake command output (the engine, the real
namespaces and the real sysctls are the integration tier's: ``test_master_crash.py``,
``tests/integration/test_verify_leftovers.py``)."""

from __future__ import annotations

import os

from rune_master.ops.verify import Trace, namespace_traces, namespaces, process_traces, report

NFT_TABLES = "table inet rune_conduits\ntable inet rune_shaper\ntable ip filter\n"


def fake_proc(tmp_path, processes: dict[int, str]):
    for pid, argv in processes.items():
        (tmp_path / str(pid)).mkdir()
        (tmp_path / str(pid) / "cmdline").write_bytes(argv.replace(" ", "\0").encode() + b"\0")
    (tmp_path / "self").mkdir()  # not a pid: ignored
    return tmp_path


def test_a_scheduler_left_running_is_found_and_nothing_else(tmp_path):
    proc = fake_proc(tmp_path, {
        41: "/usr/bin/python3 -m channel.shaper.scheduler --control-fd 5 --realtime",
        42: "/usr/bin/python3 -m rune_master.cli serve",
        43: "sleep 600"})
    (found,) = process_traces(proc)
    assert found.kind == "process" and found.name == "pid 41"
    assert "--control-fd 5" in found.detail


def test_our_tables_and_queue_rule_are_found_in_each_namespace_and_no_others():
    outputs = {("/ns/a", "nft"): NFT_TABLES, ("/ns/b", "nft"): "table ip filter\n"}
    found = namespace_traces(["/ns/a", "/ns/b"], lambda path, argv: outputs[(path, argv[0])])
    assert [(t.kind, t.name.split()[-1], t.detail) for t in found] == [
        ("nft", "rune_conduits", "/ns/a"), ("nft", "rune_shaper", "/ns/a")]


def test_a_namespace_is_listed_once_however_many_processes_share_it(tmp_path):
    proc = fake_proc(tmp_path, {7: "a", 8: "b"})
    for pid in (7, 8):
        (proc / str(pid) / "ns").mkdir()
        os.symlink(f"/proc/{os.getpid()}/ns/net", proc / str(pid) / "ns" / "net")
    named = tmp_path / "named"
    named.mkdir()
    assert len(namespaces(proc, named)) == 1


def test_the_report_says_nothing_is_left_or_lists_each_thing():
    assert report([]).endswith("nothing of the testbed is left on this machine")
    text = report([Trace("network", "rune-e1-experiment"), Trace("sysctl", "gc_thresh3",
                                                                  "5412, was 1024")])
    assert text.splitlines()[0].startswith("verify: 2 thing(s)")
    assert "rune-e1-experiment" in text and "5412, was 1024" in text


def test_a_kept_runtime_is_said_apart_from_what_was_left():
    from rune_master.site.shared_runtime import is_kept, labels

    assert is_kept(labels("robot:t", "sha256:ab"))
    assert not is_kept({**labels("robot:t", "sha256:ab"), "rune.experiment": "e1"})
    assert not is_kept({"rune.project": "rune-testbed", "rune.role": "logs"}) and not is_kept(None)
    text = report([], {"robot:t@sha256:ab": ["v1", "v2", "v3", "v4"]})
    first, kept = text.splitlines()
    assert first.endswith("nothing of the testbed is left on this machine")
    assert kept.startswith("kept: the runtime of robot:t@sha256:ab (4 volumes")


def test_the_mediums_tables_and_guards_on_the_host_are_found():
    host = ("table bridge rune_medium_br_1a2b\ntable inet rune_medium_br_1a2b\n"
            "table bridge rune_guard_veth1234\ntable bridge docker_something\n")
    found = namespace_traces([None], lambda path, argv: host)
    assert [t.name.split()[-1] for t in found] == [
        "rune_medium_br_1a2b", "rune_medium_br_1a2b", "rune_guard_veth1234"]
