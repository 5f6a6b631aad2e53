"""nft in a namespace through libnftables (channel.nftables via LocalNetns.run): the table
lands in that namespace and no other, without a fork, from several threads at once; nft's own
errors come back naming the namespace."""

from __future__ import annotations

import subprocess
import uuid
from concurrent.futures import ThreadPoolExecutor

import pytest
from netnslab import NetnsLab

from channel import netns as netns_module
from channel import nftables
from channel.netns import NetnsError

pytestmark = [pytest.mark.root, pytest.mark.usefixtures("root_user")]


def table(name: str) -> str:
    return (f"table inet {name} {{\n  chain out {{ type filter hook output priority 0; "
            "policy accept; }\n}\n")


def tables_in(path: str) -> str:
    """What nft, the program, sees in the namespace."""
    return subprocess.run(["nsenter", f"--net={path}", "nft", "list", "tables"], check=True,
                          capture_output=True, text=True).stdout


def test_the_library_is_there_and_loads_a_table_without_a_fork(monkeypatch):
    assert nftables.load() is not None, "libnftables (Debian libnftables1) is missing"
    with NetnsLab(f"nf{uuid.uuid4().hex[:5]}", 1) as lab:
        (node,) = lab.nodes

        def no_fork(*args, **kwargs):
            raise AssertionError(f"forked {args[0]}")

        monkeypatch.setattr(netns_module.subprocess, "run", no_fork)
        node.ns.run(["nft", "-f", "-"], table("rune_nfttest"))
        listed = node.ns.run(["nft", "list", "tables"])
        missing = node.ns.run(["nft", "list", "table", "ip", "filter"], check=False)
        monkeypatch.undo()
        assert "table inet rune_nfttest" in listed.stdout
        assert missing.returncode == 1 and "No such file or directory" in missing.stderr
        assert "rune_nfttest" in tables_in(node.netns_path)
        assert "rune_nfttest" not in subprocess.run(["nft", "list", "tables"], check=True,
                                                    capture_output=True, text=True).stdout
        node.ns.run(["nft", "delete", "table", "inet", "rune_nfttest"])
        assert "rune_nfttest" not in tables_in(node.netns_path)


def test_an_error_of_nft_names_the_namespace_and_what_nft_said():
    with NetnsLab(f"nf{uuid.uuid4().hex[:5]}", 1) as lab:
        (node,) = lab.nodes
        with pytest.raises(NetnsError) as caught:
            node.ns.run(["nft", "-f", "-"], "table inet broken {\n  chain c { nonsense; }\n}\n")
        assert node.netns_path in str(caught.value) and "syntax error" in str(caught.value)


def test_threads_each_load_into_their_own_namespace():
    with NetnsLab(f"nf{uuid.uuid4().hex[:5]}", 6) as lab:
        def load(i: int) -> None:
            for _ in range(20):  # the threads interleave their setns and library calls
                lab.nodes[i].ns.run(["nft", "-f", "-"], table(f"t{i}"))
                lab.nodes[i].ns.run(["nft", "delete", "table", "inet", f"t{i}"])
            lab.nodes[i].ns.run(["nft", "-f", "-"], table(f"t{i}"))

        with ThreadPoolExecutor(6) as pool:
            list(pool.map(load, range(6)))
        for i, node in enumerate(lab.nodes):
            listed = tables_in(node.netns_path)
            assert f"table inet t{i}" in listed
            assert all(f"t{j}" not in listed for j in range(6) if j != i)


def test_nft_in_process_still_runs_with_a_socket_per_robot_for_1100_robots():
    """libnftables calls select() on the socket it opens, and glibc aborts past FD_SETSIZE
    (1,024): the shaper's long-lived sockets (a netlink socket per robot) are kept at or above
    1,024 (netlink.kept_high), so the descriptors below stay free for it. Here 1,100 kept
    sockets are open while a table goes into a namespace, in process."""
    import resource
    import socket

    from channel.shaper.netlink import HIGH_FD, kept_high

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, min(4096, hard)), hard))
    held = []
    try:
        for _ in range(1100):
            held.append(kept_high(socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, 0)))
        assert min(s.fileno() for s in held) >= HIGH_FD
        with NetnsLab(f"nf{uuid.uuid4().hex[:5]}", 1) as lab:
            (node,) = lab.nodes
            node.ns.run(["nft", "-f", "-"], table("rune_many_fds"))
            assert "rune_many_fds" in tables_in(node.netns_path)
    finally:
        for s in held:
            s.close()
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
