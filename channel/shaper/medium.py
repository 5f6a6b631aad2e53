"""The per-receiver medium: every frame reaches each receiver with its own ΔQ, hop by hop.

The sender-side backends (``netem.py``, ``nfqueue.py``) shape a robot's egress by destination
IP: one frame gets one ΔQ, so broadcast and multicast are dropped, and a packet relayed by B
is shaped by its end pair (the thesis' chapter 8.1 limit). This shaper works where the frames
meet instead, on the experiment network's bridge, outside every robot's namespace:

* A bridge **floods** a broadcast or multicast frame as one copy per port, and netfilter's
  bridge ``forward`` hook sees each copy with its in port (the sender's) and out port (the
  receiver's). So each copy is one ordered pair, whatever the frame: unicast, IPv4
  broadcast (limited or subnet), IPv4/IPv6 multicast, IPv6 link-local.
* A unicast frame goes to its layer-2 next hop only (``flood off`` on every port: a frame for
  an unknown MAC goes nowhere rather than to all). A packet A → C that B forwards is two
  frames, (A, B) and then (B, C), each shaped as its hop.
* The pair is the **ports**, never an address, so a robot that changes its IP or MAC, or
  flushes its own qdiscs, nft tables and routes (a forwarding robot has ``CAP_NET_ADMIN``
  in its namespace), changes nothing about the ΔQ its frames get.

The kernel state, all in the bridge's namespace (the host's, for one engine):

* ``bridge rune_medium_<bridge>``: the forward chain drops the copy of a pair that is not
  connected (``live`` set of port pairs: in the kernel, so the out-of-range copies of a
  broadcast cost nothing) and sets the copy's skb priority to its sender's HTB class;
* an HTB qdisc on every robot's port, toward the robot: one class per sender (rate = the
  pair's bandwidth), chosen by that priority;
* ``inet rune_medium_<bridge>``: br_netfilter hands each bridged IPv4/IPv6 copy to the inet
  forward hook, where one NFQUEUE rule (xtables' target, over nfnetlink: ``nfnetlink.py``)
  queues it to the user-space scheduler (``scheduler.py``), which draws its loss (independently
  per receiver) and holds it for the pair's delay and jitter, keyed by (in port, out port).

ARP is not IP, so br_netfilter does not queue it: it passes between connected pairs, cut
pairs drop it, and it gets no loss or delay. Everything carries the comment ``rune-medium``;
``rune down`` removes a medium's tables, and its exception to the engine's isolation
(``isolation_exception``), whose bridge has gone (``medium_tables``).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from channel.deltaq import DeltaQ, DeltaQMatrix
from channel.netns import LocalNetns, Netns, NetnsError, bridge_port, entered_netns
from channel.shaper import nfnetlink
from channel.shaper.base import ShaperError, quantise_step
from channel.shaper.batch import CUT_ROW, as_row, htb_class_batch
from channel.shaper.changes import LinkChanges
from channel.shaper.neighbours import NeighbourTable
from channel.shaper.netlink import (
    BATCH_SEQ_BASE,
    Link,
    NetlinkError,
    Request,
    RtnlSocket,
    bridge_port_flood,
    htb_class,
    htb_qdisc_add,
    ready_now,
    root_qdisc_delete,
)
from channel.shaper.nfqueue import SchedulerClient
from channel.shaper.spec import MIN_RATE_BPS, htb_burst_bytes, htb_quantum, quantise

TABLE_PREFIX = "rune_medium_"
COMMENT = "rune-medium"
#: Queue numbers are per namespace; one medium per bridge, so its number is the bridge's.
QUEUE_BASE = 8000
#: Before br_netfilter's own hook (0) and the engine's filter chains.
BRIDGE_PRIORITY = -200
QUEUE_PRIORITY = -150
BRIDGE_SYSCTLS = ("bridge-nf-call-iptables", "bridge-nf-call-ip6tables")
HTB_MAJOR = 0x10000
#: The engine's chain that its FORWARD runs before its own network isolation (Docker's).
DOCKER_USER = "DOCKER-USER"


def isolation_exception(bridge: str) -> list[str]:
    """The iptables rule (after ``-I/-C/-D DOCKER-USER``) that accepts the bridge's own frames.

    br_netfilter hands every bridged IPv4 frame to iptables' FORWARD too, and Docker's isolation
    of an internal network drops what is addressed outside its subnet: limited broadcast
    (255.255.255.255) and every IPv4 multicast group (DDS discovery's 239.255.0.1, mDNS's
    224.0.0.251) would never cross the medium. By then the medium's own tables have decided who
    hears what; this lets the engine's chain agree."""
    return ["-i", bridge, "-o", bridge, "-m", "comment", "--comment",
            f"{COMMENT} bridge={bridge}", "-j", "ACCEPT"]


def table_name(bridge: str) -> str:
    """The medium's nft table for ``bridge`` (nft names take no ``-``)."""
    name = TABLE_PREFIX + bridge.replace("-", "_")
    if not all(c.isalnum() or c == "_" for c in name):
        raise ShaperError(f"bridge {bridge!r} cannot name an nft table")
    return name


def bridge_ruleset(bridge: str) -> str:
    """The bridge family table (input for ``nft -f -``)."""
    table, tag = table_name(bridge), json.dumps(f"{COMMENT} bridge={bridge}")
    return "\n".join([
        f"table bridge {table} {{",
        f"  comment {tag}",
        "  set ports { type ifname; }",
        "  set live { type ifname . ifname; }",
        "  map sender_class { type ifname : classid; }",
        "  chain forward {",
        f"    type filter hook forward priority {BRIDGE_PRIORITY}; policy accept;",
        "    iifname != @ports accept",
        f"    iifname . oifname != @live drop comment {tag}",
        "    meta priority set iifname map @sender_class",
        "  }",
        "}",
        f"table inet {table} {{",
        f"  comment {tag}",
        "  chain to_scheduler {",
        f"    type filter hook forward priority {QUEUE_PRIORITY}; policy accept;",
        f'    iifname != "{bridge}" accept',
        f'    oifname != "{bridge}" accept',
        "  }",
        "}",
    ]) + "\n"


def delete_ruleset(bridge: str) -> str:
    table = table_name(bridge)
    return f"delete table bridge {table}\ndelete table inet {table}\n"


@dataclass
class Port:
    """One robot on the medium: its bridge port (in the bridge's namespace) and its slot."""

    node_id: str
    name: str
    ifindex: int
    slot: int
    attached: bool = True

    @property
    def classid(self) -> int:
        """Its class, as a sender, on every other robot's port."""
        return HTB_MAJOR | (self.slot + 1)

    @property
    def key(self) -> bytes:
        """How the scheduler names this robot as a receiver: its port's ifindex."""
        return self.ifindex.to_bytes(4, "big")


class MediumShaper:
    """Per-receiver, per-hop shaping on the experiment network's bridge (module docstring).

    ``bridge_netns``: where the bridge is (default: this process's namespace, the host's for
    one engine). The robots' namespaces are only read, to find each one's bridge port.
    """

    name = "medium"

    def __init__(self, bridge_netns: Netns | None = None,
                 scheduler: Callable[[], SchedulerClient] = SchedulerClient,
                 neighbours: NeighbourTable | None = None) -> None:
        self._host = bridge_netns or LocalNetns.own()
        self._neighbours = NeighbourTable() if neighbours is None else neighbours
        self._new_scheduler = scheduler
        self._scheduler: SchedulerClient | None = None
        self._rtnl: RtnlSocket | None = None
        self._nfnl: nfnetlink.NfnlSocket | None = None  # the live set's updates, every step
        self.bridge: str | None = None
        self._bridge_index = 0
        self.ports: list[Port] = []
        self._by_id: dict[str, int] = {}
        self._applied = np.zeros((0, 0, len(CUT_ROW)), dtype=np.int64)
        self._rate = np.zeros((0, 0), dtype=np.int64)
        self._plan: tuple[tuple[str, ...], int, np.ndarray, np.ndarray] | None = None
        self._generation = 0
        self._changes = LinkChanges()  # each step's changes over its links (changes.py)
        self._primed = False  # what it kept of the last step is what every pair has

    # -- attach ------------------------------------------------------------------------------
    def attach(self, node_id: str, netns: Netns, ifname: str, peers: Mapping[str, str]) -> None:
        """Find ``ifname``'s bridge port and put the robot on the medium, every pair cut."""
        if node_id in self._by_id:
            raise ShaperError(f"node {node_id} is already attached")
        n = len(self.ports) + 1
        try:
            # each robot's ARP entry for each other: the table all namespaces share
            # (neighbours.py); without room, 43 % of pairs never resolved at 50 robots
            self._neighbours.ensure(n * (n - 1))
        except (OSError, ValueError) as err:
            raise ShaperError(f"node {node_id}: {err}") from err
        self._attach_link(node_id, self._port_of(node_id, netns, ifname))

    def attach_port(self, node_id: str, name: str) -> None:
        """Put a port that is already on the bridge on the medium as robot ``node_id``, every
        pair cut: a stand-in for a robot on another node (``span.py``)."""
        if node_id in self._by_id:
            raise ShaperError(f"node {node_id} is already attached")
        try:
            link = self.rtnl.link(self._host.ifindex(name))
        except (OSError, NetnsError) as err:
            raise ShaperError(f"node {node_id}: port {name}: {err}") from err
        if self.bridge is None or link.master != self._bridge_index:
            raise ShaperError(f"node {node_id}: {name} is not on the medium's bridge")
        self._attach_link(node_id, link)

    def seal(self, ports: list[str]) -> None:
        """Nothing that comes in from ``ports`` (on the bridge, but no robot's) is forwarded:
        the engine's own tunnel, where the medium spans nodes by its own (``span.py``). Nothing
        goes to them either: no pair of theirs is ever live."""
        table = table_name(self._bridge)
        self._nft("".join(f'insert rule bridge {table} forward iifname "{p}" drop\n'
                          for p in ports), f"medium on {self.bridge}: seal {', '.join(ports)}")

    def _attach_link(self, node_id: str, port_link: Link) -> None:
        if self.bridge is None:
            self._open(node_id, port_link.master)
        elif self._bridge_index != port_link.master:
            raise ShaperError(f"node {node_id}: {port_link.name} is not on bridge {self.bridge}")
        port = Port(node_id, port_link.name, port_link.ifindex, len(self.ports))
        self._add_port(port)
        self._by_id[node_id] = len(self.ports)
        self.ports.append(port)
        n = len(self.ports)
        applied = np.tile(CUT_ROW, (n, n, 1))
        applied[: n - 1, : n - 1] = self._applied
        rate = np.full((n, n), MIN_RATE_BPS, dtype=np.int64)
        rate[: n - 1, : n - 1] = self._rate
        self._applied, self._rate = applied, rate
        self._generation += 1
        self._primed = False  # its pairs start CUT, whatever the last step gave them

    def _port_of(self, node_id: str, netns: Netns, ifname: str) -> Link:
        """The host end of the robot's veth (``channel.netns.bridge_port``)."""
        try:
            link = bridge_port(netns, ifname, self._host)
        except NetnsError as err:
            raise ShaperError(f"node {node_id}: {err}") from err
        if not link.master:
            raise ShaperError(f"node {node_id}: {ifname}'s other end {link.name} is on no "
                              f"bridge in {self._host.path}")
        return link

    @property
    def rtnl(self) -> RtnlSocket:
        if self._rtnl is None:
            self._rtnl = self._host.rtnl()
        return self._rtnl

    @property
    def scheduler(self) -> SchedulerClient:
        if self._scheduler is None:
            self._scheduler = self._new_scheduler()
        return self._scheduler

    def _open(self, node_id: str, bridge_index: int) -> None:
        """The first robot: the bridge's tables, br_netfilter on, the scheduler's queue."""
        try:
            bridge = self.rtnl.link(bridge_index).name
        except OSError as err:
            raise ShaperError(f"node {node_id}: bridge {bridge_index}: {err}") from err
        queue_num = QUEUE_BASE + bridge_index
        if queue_num > 0xFFFF:
            raise ShaperError(f"bridge {bridge} (ifindex {bridge_index}): no queue number left")
        self._bridge_sysctls(bridge)
        self._radio_like(bridge)
        self._engine_isolation(bridge, add=True)
        self._nft(bridge_ruleset(bridge), f"create the medium's tables on {bridge}")
        self.bridge, self._bridge_index = bridge, bridge_index
        try:
            self._host.nfnetlink(nfnetlink.queue_rule("inet", table_name(bridge),
                                                      "to_scheduler", queue_num),
                                 f"add NFQUEUE {queue_num} rule")
            self.scheduler.bind_medium(queue_num, self._host.path)
        except (NetnsError, ShaperError) as err:
            self.close()
            raise ShaperError(f"medium on {bridge}: {err}") from err

    def _radio_like(self, bridge: str) -> None:
        """A radio's every station hears a multicast frame, joined to its group or not: no
        IGMP/MLD snooping (a switch's, which would forward to members only). Once per run."""
        try:
            self._host.run(["ip", "link", "set", "dev", bridge, "type", "bridge",
                            "mcast_snooping", "0"], None, True)
        except NetnsError as err:
            raise ShaperError(f"medium on {bridge}: multicast snooping off: {err}") from err

    def _engine_isolation(self, bridge: str, add: bool) -> None:
        """The engine's isolation excepted for the bridge's own frames (``isolation_exception``),
        or the exception taken away; nothing where the engine has no such chain."""
        iptables = ["iptables", "-w", "5"]
        if self._host.run([*iptables, "-S", DOCKER_USER], None, False).returncode != 0:
            return
        rule = isolation_exception(bridge)
        there = self._host.run([*iptables, "-C", DOCKER_USER, *rule], None, False).returncode == 0
        if there == add:
            return
        try:
            self._host.run([*iptables, "-I" if add else "-D", DOCKER_USER, *rule], None, True)
        except NetnsError as err:
            raise ShaperError(f"medium on {bridge}: the engine's isolation: {err}") from err

    def _bridge_sysctls(self, bridge: str) -> None:
        """Bridged IP frames through the inet hooks (br_netfilter); the engine sets them so."""
        with entered_netns(self._host.path):
            for name in BRIDGE_SYSCTLS:
                path = f"/proc/sys/net/bridge/{name}"
                try:  # written only when it must be: an agent's /proc/sys is read-only
                    with open(path) as f:
                        on = f.read().strip() == "1"
                    if not on:
                        with open(path, "w") as f:
                            f.write("1\n")
                except OSError as err:
                    raise ShaperError(f"medium on {bridge}: {path}: {err.strerror} "
                                      "(is br_netfilter loaded?)") from err

    def _add_port(self, port: Port) -> None:
        """Its HTB (a class per sender so far), its class on every port so far, the nft sets,
        the scheduler's slot, no unknown-unicast flooding."""
        def cls(ifindex: int, classid: int, what: str) -> Request:
            return Request(htb_class(ifindex, classid, MIN_RATE_BPS,
                                     htb_burst_bytes(MIN_RATE_BPS), htb_quantum(MIN_RATE_BPS),
                                     create=True), what)

        requests = [Request(bridge_port_flood(port.ifindex, False), f"flood off on {port.name}"),
                    Request(htb_qdisc_add(port.ifindex), f"add root htb qdisc on {port.name}")]
        for other in self.ports:
            requests.append(cls(port.ifindex, other.classid,
                                f"add htb class for {other.node_id} on {port.name}"))
            requests.append(cls(other.ifindex, port.classid,
                                f"add htb class for {port.node_id} on {other.name}"))
        # a sender's own class on its own port is never used, but keeps minors = slots
        try:
            self.rtnl.transact(requests)
        except OSError as err:
            raise ShaperError(f"node {port.node_id} ({port.name}): {err}") from err
        table = table_name(self._bridge)
        self._nft(f'add element bridge {table} ports {{ "{port.name}" }}\n'
                  f'add element bridge {table} sender_class {{ "{port.name}" : '
                  f"{port.classid >> 16:x}:{port.classid & 0xFFFF:x} }}\n",
                  f"node {port.node_id}: add {port.name} to the medium")
        self.scheduler.add_port(port.slot, port.ifindex)

    @property
    def _bridge(self) -> str:
        if self.bridge is None:
            raise ShaperError("the medium has no robot attached")
        return self.bridge

    def _nft(self, script: str, what: str) -> None:
        try:
            self._host.run(["nft", "-f", "-"], script, True)
        except NetnsError as err:
            raise ShaperError(f"{what}: {err}") from err

    # -- every step --------------------------------------------------------------------------
    def apply_matrix(self, matrix: DeltaQMatrix) -> int:
        """A whole step: each ordered pair of attached robots gets its quantised ΔQ.

        After the first step, the step's changes are found over its links only
        (``changes.LinkChanges``): what it kept of the last step is what is applied to every
        attached pair, until an attach or a one-row apply (the next step compares every pair).
        """
        self._check_alive()
        if not self.ports:
            return 0
        idx, port_of = self._index_in(matrix.nodes)
        primed = self._primed and self._changes.nodes == matrix.nodes
        self._primed = False
        if primed:
            try:
                flats, rows = self._changes.step(matrix)
            except ValueError as err:
                raise ShaperError(f"ΔQ matrix over {len(matrix.nodes)} nodes: {err}") from err
            si, ri = np.divmod(flats, len(matrix.nodes))
            si, ri = port_of[si], port_of[ri]
            ours = (si >= 0) & (ri >= 0)
            count = self._put(si[ours], ri[ours], rows[ours])
        else:
            new = quantise_step(matrix)[np.ix_(idx, idx)]
            si, ri = np.nonzero((new != self._applied).any(axis=2))
            count = self._put(si, ri, new[si, ri])
            self._changes = LinkChanges()
            self._changes.step(matrix)
        self._primed = True  # not reached if the kernel refused: the next step starts afresh
        return count

    def apply(self, node_id: str, row: Mapping[str, DeltaQ]) -> int:
        """One sender's row (peers not named keep theirs)."""
        self._check_alive()
        i = self._index(node_id)
        receivers, rows = [], []
        for peer, dq in row.items():
            try:
                rows.append(as_row(quantise(dq)))
            except ValueError as err:
                raise ShaperError(f"node {node_id} → {peer}: {err}") from err
            receivers.append(self._index(peer))
        self._primed = False  # the next step compares every pair again
        ri = np.array(receivers, dtype=np.int64)
        return self._put(np.full(len(ri), i), ri, np.array(rows, dtype=np.int64).reshape(-1, 5))

    def _index(self, node_id: str) -> int:
        try:
            return self._by_id[node_id]
        except KeyError:
            raise ShaperError(f"node {node_id} is not attached") from None

    def _index_in(self, nodes: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Each port's place in a matrix over ``nodes``, and each place's attached port
        (-1: none)."""
        plan = self._plan
        if plan is None or plan[0] != nodes or plan[1] != self._generation:
            position = {n: j for j, n in enumerate(nodes)}
            missing = [p.node_id for p in self.ports if p.attached and p.node_id not in position]
            if missing:
                raise ShaperError(f"medium on {self.bridge}: robots missing from the ΔQ "
                                  f"matrix: {missing[:5]}")
            idx = np.array([position.get(p.node_id, 0) for p in self.ports], dtype=np.int64)
            port_of = np.full(len(nodes), -1, dtype=np.int64)
            for k, p in enumerate(self.ports):
                if p.attached:
                    port_of[idx[k]] = k
            plan = self._plan = (nodes, self._generation, idx, port_of)
        return plan[2], plan[3]

    def _put(self, si: np.ndarray, ri: np.ndarray, rows: np.ndarray) -> int:
        """Program the pairs (sender port ``si``, receiver port ``ri``) of attached robots
        whose quantised row is not ``rows`` already; returns how many."""
        attached = np.array([p.attached for p in self.ports])
        keep = attached[si] & attached[ri] & (si != ri)
        keep &= (rows != self._applied[si, ri]).any(axis=1)
        si, ri, rows = si[keep], ri[keep], rows[keep]
        if not len(si):
            return 0
        live = rows[:, 0] == 0
        was_live = self._applied[si, ri, 0] == 0
        slots = np.array([p.slot for p in self.ports], dtype=np.int64)
        keys = np.array([p.key for p in self.ports], dtype="S4")
        if live.any():  # delay, jitter, loss first: a pair goes live with its ΔQ in place
            self.scheduler.update_many(slots[si[live]], keys[ri[live]], rows[live])
        moved = live & (rows[:, 1] != self._rate[si, ri])
        if moved.any():
            self._send_htb(si[moved], ri[moved], rows[moved, 1])
            self._rate[si[moved], ri[moved]] = rows[moved, 1]
        names = [p.name for p in self.ports]
        if (up := live & ~was_live).any():
            self._live_set(names, si[up], ri[up], add=True)
        if (down := ~live & was_live).any():
            self._live_set(names, si[down], ri[down], add=False)
        self._applied[si, ri] = rows
        return len(si)

    def _live_set(self, names: list[str], senders: np.ndarray, receivers: np.ndarray,
                  add: bool) -> None:
        """Connect (or cut) pairs in the bridge table's ``live`` set: one nf_tables batch."""
        keys = [nfnetlink.ifname_key(names[s], names[r]) for s, r in zip(senders, receivers,
                                                                           strict=True)]
        what = f"medium on {self.bridge}: {'connect' if add else 'cut'} {len(keys)} pairs"
        batch, last = nfnetlink.set_elements("bridge", table_name(self._bridge), "live", keys,
                                             add)
        try:
            if self._nfnl is None:
                with entered_netns(self._host.path):
                    self._nfnl = nfnetlink.NfnlSocket.open()
            self._nfnl.send(batch, what, last)
        except OSError as err:
            raise ShaperError(f"{what}: {err}") from err

    def _send_htb(self, senders: np.ndarray, receivers: np.ndarray, rates: np.ndarray) -> None:
        ifindex = np.array([p.ifindex for p in self.ports], dtype=np.int64)
        classid = np.array([p.classid for p in self.ports], dtype=np.int64)
        payload = htb_class_batch(ifindex[receivers], classid[senders], rates, BATCH_SEQ_BASE)
        rtnl = self.rtnl
        try:
            rtnl.send_batch(payload)
            if ready_now([rtnl.fileno()]):
                rtnl.drain_errors(lambda seq: self._describe(seq, senders, receivers))
        except OSError as err:
            raise ShaperError(f"medium on {self.bridge}: {err}") from err

    def _describe(self, seq: int, senders: np.ndarray, receivers: np.ndarray) -> tuple[str, ...]:
        j = seq - BATCH_SEQ_BASE
        if 0 <= j < len(senders):
            return ("change htb class", self.ports[senders[j]].node_id, "→",
                    self.ports[receivers[j]].node_id)
        return ("change htb class, message", str(seq))

    def _check_alive(self) -> None:
        if self._scheduler is not None:
            self._scheduler.check_alive()

    def flush(self, timeout_s: float = 1.0) -> None:
        if self._scheduler is not None:
            self._scheduler.fence(timeout_s)

    def stats(self, node_id: str) -> dict[str, float]:
        """The scheduler's counters for one sender (passed, dropped, unknown, max_late_ms)."""
        slot = self.ports[self._index(node_id)].slot
        return self.scheduler.stats().get(str(slot), {})

    def attached(self) -> list[str]:
        return [p.node_id for p in self.ports if p.attached]

    def port(self, node_id: str) -> Port:
        """A robot's port on the bridge (its host end of the veth: ``channel.capture``)."""
        return self.ports[self._index(node_id)]

    @property
    def bridge_netns(self) -> Netns:
        return self._host

    # -- the end -----------------------------------------------------------------------------
    def detach(self, node_id: str, namespace_going: bool = False) -> None:
        """Every pair to and from it cut, its slot gone; its port goes with its container."""
        i = self._index(node_id)
        port = self.ports[i]
        others = np.arange(len(self.ports))
        cut = np.tile(CUT_ROW, (2 * len(others), 1))
        self._put(np.r_[np.full(len(others), i), others], np.r_[others, np.full(len(others), i)],
                  cut)  # every pair to and from it; what is linked stays as LinkChanges kept it
        port.attached = False
        del self._by_id[node_id]
        self._generation += 1
        table = table_name(self._bridge)
        self._nft(f'delete element bridge {table} ports {{ "{port.name}" }}\n',
                  f"node {node_id}: take {port.name} off the medium")
        if self._scheduler is not None:
            self._scheduler.detach(port.slot)

    def close(self, namespaces_going: bool = False) -> None:
        """The bridge's tables, the scheduler, the sockets; the ports' qdiscs too, unless
        the containers (and their veths) are going anyway. Always the tables: they are in
        the bridge's namespace, which stays."""
        errors = []
        if self.bridge is not None:
            if not namespaces_going:
                requests = [Request(root_qdisc_delete(p.ifindex), f"delete qdisc on {p.name}")
                            for p in self.ports]
                try:
                    self.rtnl.transact(requests, ignore=frozenset({2, 19, 22}))
                except NetlinkError as err:
                    errors.append(str(err))
            try:
                self._host.run(["nft", "-f", "-"], delete_ruleset(self.bridge), True)
            except NetnsError as err:
                errors.append(str(err))
            try:
                self._engine_isolation(self.bridge, add=False)
            except ShaperError as err:
                errors.append(str(err))
            self.bridge = None
        if self._scheduler is not None:
            self._scheduler.close()
            self._scheduler = None
        for sock in (self._rtnl, self._nfnl):
            if sock is not None:
                sock.close()
        self._rtnl = self._nfnl = None
        self.ports, self._by_id = [], {}
        if errors:
            raise ShaperError(f"medium: teardown incomplete: {'; '.join(errors)}")


def medium_tables(netns: Netns) -> list[tuple[str, str, str]]:
    """Every medium table in ``netns``: (family, name, its bridge), for ``rune down`` and
    ``rune verify``. The bridge is in the table's comment (nft's JSON leaves comments out)."""
    listed = netns.run(["nft", "-j", "list", "tables"], None, False)
    if listed.returncode != 0:
        return []
    found = []
    for item in json.loads(listed.stdout or "{}").get("nftables", []):
        table = item.get("table") or {}
        family, name = str(table.get("family")), str(table.get("name", ""))
        if name.startswith(TABLE_PREFIX):
            found.append((family, name))
    bridges = {}
    for family, name in found:  # the bridge table's listing: the inet one's holds xt targets
        if family == "bridge":
            text = netns.run(["nft", "list", "table", family, name], None, False).stdout
            bridges[name] = text.partition(f"{COMMENT} bridge=")[2].partition('"')[0]
    return [(family, name, bridges.get(name, "")) for family, name in found]


def remove_orphan_tables(netns: Netns, every: bool = False) -> list[str]:
    """Delete the medium tables whose bridge has gone (``every``: all of them); their names.
    A master that crashed left them; the bridge went with its network."""
    removed = []
    for family, name, bridge in medium_tables(netns):
        if not every and bridge:
            try:
                netns.ifindex(bridge)
                continue  # its experiment is still running
            except NetnsError:
                pass
        netns.run(["nft", "delete", "table", family, name], None, False)
        removed.append(f"{family} {name}")
    removed += remove_orphan_exceptions(netns, every)
    return removed


def remove_orphan_exceptions(netns: Netns, every: bool = False) -> list[str]:
    """Delete the medium's ``isolation_exception`` rules whose bridge has gone (``every``:
    all); what was removed."""
    iptables = ["iptables", "-w", "5"]
    listed = netns.run([*iptables, "-S", DOCKER_USER], None, False)
    removed = []
    for line in listed.stdout.splitlines() if listed.returncode == 0 else []:
        if f'"{COMMENT} bridge=' not in line:
            continue
        bridge = line.partition(f"{COMMENT} bridge=")[2].partition('"')[0]
        if not every:
            try:
                netns.ifindex(bridge)
                continue
            except NetnsError:
                pass
        netns.run([*iptables, "-D", DOCKER_USER, *isolation_exception(bridge)], None, False)
        removed.append(f"iptables {DOCKER_USER} {bridge}")
    return removed
