"""The per-receiver medium across a swarm's nodes: a stand-in port for each robot elsewhere.

Docker's overlay carries no broadcast or multicast between hosts (moby/libnetwork#552), and a
unicast frame that crossed it comes into the receiving node's bridge from the engine's VXLAN
port, not from its sender's: that node could not tell whose frame it is, so could not give it
the pair's ΔQ. So the medium leaves the engine's tunnel unused (its port is sealed: nothing
from it is forwarded, and nothing goes to it, since it is no robot's port) and makes its own:

* **A stand-in per remote robot.** On each node, every robot of another node is one more port
  of the node's overlay bridge: a VXLAN device with that robot's own VNI, toward that robot's
  node, with a static FDB entry for its MAC. The node's medium (``medium.py``) takes it as one
  more robot, so each copy a local robot's frame makes toward it (unicast to its MAC,
  broadcast, multicast) is cut, rated, delayed and dropped there with that ordered pair's ΔQ,
  like any other copy, and then leaves in the tunnel.
* **A receiver per local robot.** On the robot's own node, a VXLAN device with the robot's VNI
  takes what the other nodes' stand-ins send and hands it straight to the robot's bridge port
  (tc ingress, mirred redirect to its egress): shaped once already, on its sender's node, it
  passes no bridge and no medium here.

So every pair is shaped exactly once, on its sender's node, and what a tunnel carries is for
one receiver. The devices are made in the node's own namespace (where their UDP sockets stay)
and moved into the overlay's, out of every robot's reach; they go with it, and ``close`` takes
them away before.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from channel.netns import LocalNetns, Netns, NetnsError
from channel.shaper.base import ShaperError
from channel.shaper.medium import MediumShaper

#: The stand-ins' UDP port: not the engine's own (4789), so the sockets never meet.
SPAN_PORT = 4790
STAND_IN_PREFIX = "rns"  # + the VNI in hex: a remote robot's port on this node's bridge
RECEIVER_PREFIX = "rnr"  # + the VNI in hex: a local robot's end of the others' tunnels
#: VNIs are the run's base plus the robot's place in the run; the base from the run's id, so
#: that two runs on one swarm do not take each other's frames.
VNI_FIRST = 0x100000
MAX_ROBOTS = 1024
VNI_BASES = ((1 << 24) - VNI_FIRST) // MAX_ROBOTS


def span_vni(experiment_id: str, index: int) -> int:
    """The VNI of the run's ``index``-th robot (its place in the run's list of robots)."""
    if not 0 <= index < MAX_ROBOTS:
        raise ShaperError(f"the medium across nodes takes at most {MAX_ROBOTS} robots")
    base = int.from_bytes(hashlib.sha256(experiment_id.encode()).digest()[:4], "big") \
        % VNI_BASES
    return VNI_FIRST + base * MAX_ROBOTS + index


def overlay_netns(network_id: str, robot: Netns, ifname: str, proc: str = "/proc",
                  pid: int | str = "self") -> LocalNetns:
    """The namespace of an overlay's bridge on this node: the one ``robot``'s interface
    ``ifname`` leads to, found in the mount table of process ``pid`` (one in the engine's own
    mount namespace: an agent in a container names its spaces' shim, under the host's
    ``proc``).

    The engine keeps it as a bind mount, ``<exec-root>/netns/1-<the network id's first ten>``;
    several engines sharing one mount table (``tests/multihost``) each have one of that name, so
    the one is told by its id as the robot's namespace knows it (the veth's IFLA_LINK_NETNSID
    against RTM_GETNSID), never by name or ifindex alone."""
    suffix = f"/netns/1-{network_id[:10]}"
    mountinfo, root = f"{proc}/{pid}/mountinfo", f"{proc}/{pid}/root"
    try:
        with open(mountinfo) as f:
            mountpoints = [line.split()[4] for line in f]
        candidates = [root + m for m in mountpoints if m.endswith(suffix)]
    except OSError as err:
        raise NetnsError(f"overlay {network_id[:12]}: {mountinfo}: {err.strerror}") from err
    try:
        rtnl = robot.rtnl()
        try:
            wanted = rtnl.link(robot.ifindex(ifname)).peer_netnsid
            for path in candidates:
                fd = os.open(path, os.O_RDONLY)
                try:
                    if wanted >= 0 and rtnl.nsid_of(fd) == wanted:
                        return LocalNetns(path)
                finally:
                    os.close(fd)
        finally:
            rtnl.close()
    except OSError as err:
        raise NetnsError(f"overlay {network_id[:12]}: {err}") from err
    raise NetnsError(f"overlay {network_id[:12]}: no namespace of it here leads to {ifname} of "
                     f"{robot.path} (looked at {len(candidates)} of its name in {mountinfo})")


def interface_mac(netns: Netns, ifname: str) -> str:
    """The MAC of ``ifname`` in ``netns`` (a robot's experiment interface)."""
    try:
        rtnl = netns.rtnl()
        try:
            return rtnl.link(netns.ifindex(ifname)).address
        finally:
            rtnl.close()
    except OSError as err:
        raise NetnsError(f"the MAC of {ifname} in {netns.path}: {err}") from err


@dataclass(frozen=True)
class RemoteRobot:
    """A robot on another node, as this node's stand-in for it needs it."""

    name: str
    vni: int
    node_address: str  # its node's address on the underlay
    mac: str  # its experiment interface's, for the bridge's static entry


class Span:
    """This node's part of the medium across nodes: the receivers of its robots, the stand-ins
    of the others' (module docstring). ``medium`` runs on the overlay's bridge; ``host`` is the
    node's own namespace, whose address on the underlay is ``address``."""

    def __init__(self, medium: MediumShaper, host: Netns, address: str, mtu: int,
                 port: int = SPAN_PORT) -> None:
        self.medium = medium
        self.host = host
        self.address = address
        self.mtu = mtu
        self.port = port
        self.devices: list[str] = []

    @property
    def overlay(self) -> Netns:
        return self.medium.bridge_netns

    def open(self, local: Mapping[str, int], remote: Iterable[RemoteRobot]) -> None:
        """Receivers for ``local`` (robot → VNI; each already on the medium), stand-ins for
        ``remote``; then the engine's own tunnel sealed. On failure what was made is removed."""
        remote = list(remote)
        bridge = self.medium.bridge
        if bridge is None:
            raise ShaperError("the medium across nodes: no robot of this node is on the medium")
        receivers = {robot: f"{RECEIVER_PREFIX}{vni:06x}" for robot, vni in local.items()}
        stand_ins = {r.name: f"{STAND_IN_PREFIX}{r.vni:06x}" for r in remote}
        try:
            self._make([(name, local[robot], None) for robot, name in receivers.items()]
                       + [(stand_ins[r.name], r.vni, r.node_address) for r in remote])
            self._batch(["ip", "-batch", "-"],
                        [f"link set dev {name} master {bridge} up" for name in stand_ins.values()]
                        + [f"link set dev {name} up" for name in receivers.values()],
                        "bring the tunnels up")
            self._batch(["tc", "-batch", "-"], [
                line for robot, name in receivers.items() for line in (
                    f"qdisc add dev {name} ingress",
                    f"filter add dev {name} parent ffff: protocol all prio 1 u32 match u32 0 0 "
                    f"action mirred egress redirect dev {self.medium.port(robot).name}")],
                "hand each receiver's frames to its robot")
            self._batch(["bridge", "-batch", "-"],
                        [f"fdb replace {r.mac} dev {stand_ins[r.name]} master static"
                         for r in remote], "the remote robots' MACs")
            for r in remote:
                self.medium.attach_port(r.name, stand_ins[r.name])
            ours = {p.name for p in self.medium.ports}
            self.medium.seal([p for p in self._bridge_ports(bridge) if p not in ours])
        except (ShaperError, NetnsError) as err:
            self.close()
            raise ShaperError(f"the medium across nodes, on {self.address}: {err}") from err

    def _make(self, devices: list[tuple[str, int, str | None]]) -> None:
        """The VXLAN devices, made here (their sockets stay in this node's namespace) and put
        in the overlay's namespace at once."""
        lines = []
        for name, vni, toward in devices:
            remote = f" remote {toward}" if toward else ""
            lines.append(f"link add {name} netns {self.overlay.path} mtu {self.mtu} type vxlan "
                         f"id {vni} dstport {self.port} local {self.address}{remote} nolearning")
        self.devices += [name for name, _, _ in devices]
        self._batch(["ip", "-batch", "-"], lines, "make the tunnels", where=self.host)

    def _batch(self, argv: list[str], lines: list[str], what: str,
               where: Netns | None = None) -> None:
        if not lines:
            return
        try:
            (where or self.overlay).run(argv, "\n".join(lines) + "\n", True)
        except NetnsError as err:
            raise ShaperError(f"{what}: {err}") from err

    def _bridge_ports(self, bridge: str) -> list[str]:
        done = self.overlay.run(["ip", "-o", "link", "show", "master", bridge], None, True)
        return [line.split(":")[1].strip().split("@")[0] for line in done.stdout.splitlines()
                if line.count(":") >= 2]

    def close(self) -> list[str]:
        """The devices removed (nothing to do where the overlay's namespace has gone with the
        run); what could not be, one line each."""
        devices, self.devices = self.devices, []
        if not devices or not self.overlay.in_place():
            return []
        done = self.overlay.run(["ip", "-force", "-batch", "-"],
                                "".join(f"link del dev {d}\n" for d in devices), False)
        problems = [line for line in done.stderr.splitlines() if line.strip()
                    and "Cannot find device" not in line and "Command failed" not in line]
        return [f"the medium's tunnels: {'; '.join(problems)}"] if problems else []
