"""Kernel tier: the pieces of the medium across nodes (``channel.shaper.span``) that can be
checked without a swarm. The whole of it, frames from node1 heard on node2 and node3, is
``tests/multihost/test_experiments_across_nodes.py`` (``test_the_medium_spans_nodes…``).

* ``overlay_netns`` picks, among namespaces of the overlay's name, the one the robot's veth
  leads to (by namespace id, as several engines sharing one mount table each have one);
* ``interface_mac`` reads the robot's MAC.

Reproduce: ``.venv/bin/pytest -s tests/integration/test_span.py``.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest
from netnslab import NetnsLab

from channel.netns import NetnsError
from channel.shaper.span import interface_mac, overlay_netns

pytestmark = [pytest.mark.root, pytest.mark.usefixtures("root_user")]

NETWORK_ID = "0123456789abcdef"  # an overlay's id: its namespace is "1-0123456789"


def engines_mount_table(tmp_path: Path, namespaces: list[str]) -> Path:
    """A ``proc`` folder whose ``self/mountinfo`` lists each of ``namespaces`` as an engine's
    ``<exec-root>/netns/1-<id>`` (each engine its own exec-root), reached through
    ``self/root`` as a shim's would be."""
    proc = tmp_path / "proc"
    (proc / "self").mkdir(parents=True)
    (proc / "self" / "root").symlink_to("/")
    lines = []
    for k, netns in enumerate(namespaces):
        place = tmp_path / f"engine{k}" / "netns"
        place.mkdir(parents=True)
        (place / f"1-{NETWORK_ID[:10]}").symlink_to(netns)
        lines.append(f"{100 + k} 1 0:4 net:[1] {place}/1-{NETWORK_ID[:10]} rw - nsfs nsfs rw")
    lines.append(f"200 1 0:5 / {tmp_path}/other/netns/ingress_sbox rw - nsfs nsfs rw")
    (proc / "self" / "mountinfo").write_text("\n".join(lines) + "\n")
    return proc


def test_the_overlay_namespace_is_the_one_the_robots_veth_leads_to(tmp_path):
    with NetnsLab(f"sp{uuid.uuid4().hex[:5]}", 2) as lab:
        robot, decoy = lab.nodes
        bridge_ns = f"/run/netns/{lab.bridge_netns}"
        # the decoy's namespace first: of the same name under another engine's exec-root
        proc = engines_mount_table(tmp_path, [decoy.netns_path, bridge_ns])
        found = overlay_netns(NETWORK_ID, robot.ns, robot.ifname, proc=str(proc))
        assert Path(found.path).resolve() == Path(bridge_ns).resolve()
        assert found.path.endswith(f"engine1/netns/1-{NETWORK_ID[:10]}")
        # only namespaces it does not lead to: an error naming the overlay and the robot
        proc_without = engines_mount_table(tmp_path / "without", [decoy.netns_path])
        with pytest.raises(NetnsError, match=r"overlay 0123456789ab: no namespace of it here "
                                             r"leads to exp0"):
            overlay_netns(NETWORK_ID, robot.ns, robot.ifname, proc=str(proc_without))
        mac = interface_mac(robot.ns, robot.ifname)
        assert len(mac.split(":")) == 6 and mac != "00:00:00:00:00:00"
        shown = robot.ns.run(["ip", "-o", "link", "show", robot.ifname]).stdout
        assert f"link/ether {mac} " in shown
