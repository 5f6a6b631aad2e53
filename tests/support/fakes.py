"""Fakes for the edges the master and the shaper do not own: a namespace, a container engine.

A :class:`FakeNetns` records every command asked of it and hands out :class:`FakeRtnl` sockets
that keep the netlink messages sent, so a test can read what would have reached the kernel. A
:class:`FakeRuntime` stands in for the Docker Engine: networks and containers are entries in
dicts, each container has a FakeNetns, and every call is recorded in order. Test support, not
product code.
"""

from __future__ import annotations

import hashlib
import io
import socket
import struct
import subprocess
import tarfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from ipaddress import IPv4Network

from channel.netns import NetnsError
from channel.shaper.netlink import NLM_F_ACK, Request
from rune_master.site.placement import Node
from rune_master.site.resources import ExitStatus, Leftover, Progress, Removed, SpaceSpec


class FakeRtnl:
    """A netlink socket that keeps what is sent: ``transact`` batches and step batches."""

    def __init__(self) -> None:
        self.batches: list[list[Request]] = []
        self.closed = False
        self._wakeup, self._other = socket.socketpair()

    def transact(self, requests: Sequence[Request], ignore: frozenset[int] = frozenset()) -> None:
        self.batches.append(list(requests))

    def fileno(self) -> int:
        return self._wakeup.fileno()  # a real fd that select() finds idle: no errors queued

    def drain_errors(self, describe: object) -> None:
        raise AssertionError("select said nothing was queued")

    def send_batch(self, payload: bytes) -> None:
        requests = split(payload)
        flags = [struct.unpack_from("=IHH", r.message)[2] for r in requests]
        assert not any(f & NLM_F_ACK for f in flags), "the step path waits for no ACK"
        self.batches.append(requests)

    def close(self) -> None:
        self.closed = True
        self._wakeup.close()
        self._other.close()


def split(payload: bytes) -> list[Request]:
    """The netlink messages packed in one batch."""
    out, offset = [], 0
    while offset < len(payload):
        (length,) = struct.unpack_from("=I", payload, offset)
        out.append(Request(payload[offset : offset + length], "batched"))
        offset += length
    return out


@dataclass
class FakeNetns:
    """A namespace: its interfaces by address, the commands run in it, its netlink socket."""

    path: str
    interfaces: dict[str, str] = field(default_factory=dict)  # IPv4 → interface name
    calls: list[tuple[list[str], str | None]] = field(default_factory=list)
    rtnl_socket: FakeRtnl = field(default_factory=FakeRtnl)
    nfnetlink_sent: list[tuple[bytes, str]] = field(default_factory=list)  # (batch, what)
    gone: bool = False
    #: what a command answers: (argv) → (returncode, stdout); default: 0, "" (1 for `nft list`)
    answer: Callable[[list[str]], tuple[int, str]] | None = None

    def run(self, argv: Sequence[str], input: str | None = None,
            check: bool = True) -> subprocess.CompletedProcess[str]:
        if self.gone:
            raise NetnsError(f"{' '.join(argv)}: the namespace at {self.path} is gone")
        self.calls.append((list(argv), input))
        code, out = self.answer(list(argv)) if self.answer else (int("list" in argv), "")
        if check and code:
            raise NetnsError(f"{' '.join(argv)} in {self.path} failed: refused")
        return subprocess.CompletedProcess(list(argv), code, out, "")

    def rtnl(self) -> FakeRtnl:
        return self.rtnl_socket

    def nfnetlink(self, batch: bytes, what: str, last: int = 2) -> None:
        if self.gone:
            raise NetnsError(f"{what}: the namespace at {self.path} is gone")
        self.nfnetlink_sent.append((batch, what))

    def ifindex(self, ifname: str) -> int:
        return 9

    def interface_with(self, ip: str) -> str:
        try:
            return self.interfaces[ip]
        except KeyError:
            raise NetnsError(f"no interface with address {ip} in {self.path}") from None

    def in_place(self) -> bool:
        return not self.gone


def space_log_archive(space: str, lines: bytes = b'{"event": "started"}\n') -> bytes:
    """The tar of a space's /var/log/rune, as the engine's archive API gives it."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        info = tarfile.TarInfo(f"rune/{space}.jsonl")
        info.size = len(lines)
        tar.addfile(info, io.BytesIO(lines))
    return buf.getvalue()


@dataclass
class FakeContainer:
    spec: SpaceSpec
    addresses: dict[str, str]  # network → IPv4
    netns: FakeNetns
    logs: bytes | None = None  # the tar the archive of /var/log/rune returns
    output: bytes = b""  # the program's stdout and stderr, as the engine keeps them
    exit: ExitStatus | None = None  # set when the program has ended (a test ends it)


class FakeRuntime:
    """The container engine as dicts; ``calls`` lists every request in order."""

    def __init__(self, fail_on: Callable[[str, str], bool] = lambda call, name: False) -> None:
        self.networks: dict[str, tuple[str, str, IPv4Network]] = {}  # name → (exp, role, net)
        self.containers: dict[str, FakeContainer] = {}
        self.removed: dict[str, FakeContainer] = {}  # what remove() took away, to look at after
        self.removed_networks: dict[str, tuple[str, str, IPv4Network]] = {}
        self.calls: list[tuple[str, str]] = []
        self.fail_on = fail_on  # (call, name) → raise there
        self.stuck: set[str] = set()  # networks that will not go (the engine's miscount)
        self.lock = threading.RLock()  # bring-up calls from several threads, as on an engine

    def _call(self, call: str, name: str) -> None:
        with self.lock:
            self.calls.append((call, name))
        if self.fail_on(call, name):
            raise RuntimeError(f"injected: {call} {name} refused")

    def nodes(self) -> tuple[list[Node], str, bool]:
        return [Node("fake")], "fake", False

    def used_subnets(self) -> list[IPv4Network]:
        return [n for _, _, n in self.networks.values()]

    def create_network(self, experiment: str, name: str, role: str,
                       subnet: IPv4Network) -> str:
        self._call("create_network", name)
        self.networks[name] = (experiment, role, subnet)
        return name

    def image_id(self, image: str) -> str:
        return "sha256:" + hashlib.sha256(image.encode()).hexdigest()

    def gateway(self, network: str) -> str:
        return str(next(self.networks[network][2].hosts()))

    def run_space(self, spec: SpaceSpec) -> str:
        self._call("run_space", spec.container_name)
        with self.lock:
            return self._make(spec)

    def _make(self, spec: SpaceSpec) -> str:
        addresses, interfaces = {}, {}
        for i, net in enumerate(spec.networks):
            hosts = self.networks[net][2].hosts()
            for _ in range(2 + len([c for c in self.containers.values()
                                    if net in c.addresses])):
                ip = str(next(hosts))
            addresses[net], interfaces[ip] = ip, f"eth{i}"
        self.containers[spec.container_name] = FakeContainer(
            spec, addresses, FakeNetns(f"/proc/fake/{spec.space}/ns/net", interfaces),
            logs=space_log_archive(spec.space))
        return spec.container_name

    def addresses(self, container: str) -> dict[str, str]:
        return dict(self.containers[container].addresses)

    def netns(self, container: str) -> FakeNetns:
        self._call("netns", container)
        return self.containers[container].netns

    def wait_stopped(self, container: str, timeout_s: float) -> bool:
        self._call("wait_stopped", container)
        return True

    def control(self, container: str, op: str) -> None:
        self._call(op, container)

    def terminate(self, container: str) -> None:
        self._call("terminate", container)
        with self.lock:
            c = self.containers.get(container)
            if c is not None and c.exit is None:
                c.exit = ExitStatus(143, "fake", False)  # SIGTERM's exit, as a shell reports it

    def program_output(self, container: str) -> bytes | None:
        c = self.containers.get(container)
        return None if c is None else c.output

    def exit_status(self, container: str) -> ExitStatus | None:
        c = self.containers.get(container)
        return None if c is None else c.exit

    def detach(self, container: str, network: str) -> None:
        self._call("detach", container)
        with self.lock:
            if container in self.containers:
                self.containers[container].addresses.pop(network, None)

    def remove_stopped(self, container: str) -> None:
        self._call("remove_stopped", container)
        with self.lock:
            if container in self.containers:
                self.removed[container] = self.containers.pop(container)

    def in_use(self) -> bool:
        # Always: a run that ends on an engine not in use puts back the host's ARP thresholds
        # (lifecycle: the last run out), and a fake engine cannot speak for the host's real
        # one. (It did: unit tests run beside an experiment shrank the ARP table under it, and
        # its robots stopped hearing each other.)
        return True

    def archive(self, container: str, path: str) -> bytes | None:
        self._call("archive", container)
        c = self.containers.get(container)  # none: never made (the engine says NotFound)
        return None if c is None else c.logs

    def swarm(self, timeouts: object = None) -> object:
        raise RuntimeError("the fake engine manages no swarm")

    def remove(self, experiment: str | None = None,
               progress: Progress | None = None) -> Removed:
        self._call("remove", experiment or "*")
        done = Removed()
        for name, c in list(self.containers.items()):
            if experiment in (None, c.spec.experiment):
                self.removed[name] = self.containers.pop(name)
                done.containers.append(name)
        for name, (exp, _, _) in list(self.networks.items()):
            if experiment in (None, exp):
                if name in self.stuck:
                    done.left.append(Leftover("network", name, "has active endpoints",
                                              engine_miscount=True))
                    continue
                self.removed_networks[name] = self.networks.pop(name)
                done.networks.append(name)
        return done
