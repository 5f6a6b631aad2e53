"""A network namespace, as everything done inside one reaches it: the one seam for namespaces.

A space's container holds no capability; what the testbed does to its network is done from
outside, in its namespace: bring-up asks which interface holds an address, the CONDUIT rules
are loaded there with nft, and the shaper opens netlink sockets there, runs nft there, sends
its queue rule over nfnetlink there, and has the NFQUEUE scheduler bind a queue there. All of
it goes through a :class:`Netns`: the master does it on its own host, a node's agent does it
on its node, and tests hand in a fake that records what was asked.

:class:`LocalNetns` is the real one: a namespace of this host by its path
(``/proc/<pid>/ns/net``). Netlink sockets and interface look-ups enter the namespace on the
calling thread only (``setns(2)``, no fork); so do nft commands, through libnftables
(:mod:`channel.nftables`), and the nfqueue backend's queue rule, which nft cannot write
(:mod:`channel.shaper.nfnetlink`). Any other command forks ``nsenter`` (none does in a run).
:func:`entered_netns` is the primitive all of it is built on; the NFQUEUE scheduler binds its
queues through it, and ``rune verify`` looks into namespaces through :class:`LocalNetns`.
"""

from __future__ import annotations

import ctypes
import fcntl
import os
import socket
import struct
import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    from channel.shaper.netlink import Link, RtnlSocket

SIOCGIFADDR = 0x8915
CLONE_NEWNET = 0x40000000

_libc = ctypes.CDLL(None, use_errno=True)


def setns(fd: int, nstype: int = CLONE_NEWNET) -> None:
    """setns(2) for the calling thread (os.setns arrives only in Python 3.12)."""
    if _libc.setns(fd, nstype) != 0:
        code = ctypes.get_errno()
        raise OSError(code, f"setns: {os.strerror(code)}")


def unshare_net() -> None:
    """unshare(2) a fresh network namespace for the calling thread."""
    if _libc.unshare(CLONE_NEWNET) != 0:
        code = ctypes.get_errno()
        raise OSError(code, f"unshare(CLONE_NEWNET): {os.strerror(code)}")


@contextmanager
def entered_netns(netns_path: str) -> Iterator[None]:
    """The primitive every way into a namespace is built on: the body runs on this thread
    inside ``netns_path`` (``setns(2)`` is per thread, so nothing else moves), and the thread
    always returns to the namespace it was in."""
    original = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    try:
        target = os.open(netns_path, os.O_RDONLY)
    except OSError:
        os.close(original)
        raise
    try:
        setns(target)
        try:
            yield
        finally:
            setns(original)
    finally:
        os.close(target)
        os.close(original)


class NetnsError(RuntimeError):
    """Something asked of a namespace failed; the message names the namespace and the ask."""


@runtime_checkable
class Netns(Protocol):
    """One network namespace."""

    #: where tools that enter namespaces themselves find it (nsenter, the NFQUEUE scheduler)
    path: str

    def run(self, argv: Sequence[str], input: str | None = None,
            check: bool = True) -> subprocess.CompletedProcess[str]:
        """Run a command inside it (attach and teardown only, never per step)."""
        ...

    def rtnl(self) -> RtnlSocket:
        """A NETLINK_ROUTE socket bound to it (it stays bound however long it is kept)."""
        ...

    def nfnetlink(self, batch: bytes, what: str, last: int = 2) -> None:
        """Send an nf_tables batch (:mod:`channel.shaper.nfnetlink`) inside it and wait for the
        kernel's answer to its message ``last``; NetnsError, naming ``what``, if it refused."""
        ...

    def ifindex(self, ifname: str) -> int:
        """The index of interface ``ifname`` in it."""
        ...

    def interface_with(self, ip: str) -> str:
        """The name of the interface holding IPv4 address ``ip`` (Docker's ethN order is not
        fixed, so the experiment and management interfaces are found by address)."""
        ...

    def in_place(self) -> bool:
        """Is ``path`` still this namespace? Once a container's process has exited,
        ``/proc/<pid>/ns/net`` is gone (or, the pid reused, names another one), while a socket
        of ours may keep the namespace itself alive: nothing may then be run through the path."""
        ...


def pid_netns(pid: int) -> str:
    """The path of a process's network namespace."""
    if pid <= 0:
        raise ValueError(f"not a pid: {pid}")
    return f"/proc/{pid}/ns/net"


class LocalNetns:
    """A network namespace of this host, by path; which one it is is fixed when it is made."""

    def __init__(self, path: str, timeout_s: float | None = 120.0,
                 pid: int | None = None) -> None:
        self.path = path
        self.timeout_s = timeout_s
        # the process it was found by, if it was (its cgroup: rune_master.site.usage)
        self.pid = pid
        try:
            self._inode = os.stat(path).st_ino
        except OSError as err:
            raise NetnsError(f"no network namespace at {path}: {err.strerror}") from err

    @classmethod
    def of_pid(cls, pid: int) -> LocalNetns:
        return cls(pid_netns(pid), pid=pid)

    @classmethod
    def own(cls, timeout_s: float | None = 120.0) -> LocalNetns:
        """This process's namespace (the host's, for a master or an agent on the host
        network): where the bridges of its networks are."""
        return cls(pid_netns(os.getpid()), timeout_s=timeout_s)

    def __repr__(self) -> str:
        return f"LocalNetns({self.path!r})"

    def run(self, argv: Sequence[str], input: str | None = None,
            check: bool = True) -> subprocess.CompletedProcess[str]:
        if not self.in_place():
            raise NetnsError(f"{' '.join(argv)}: the namespace at {self.path} is gone")
        done = self._nft_in_process(argv, input) if argv[:1] == ["nft"] else None
        if done is None:
            done = self._fork(argv, input)
        if check and done.returncode != 0:
            raise NetnsError(f"{' '.join(argv)} in {self.path} failed: {done.stderr.strip()}")
        return done

    def _nft_in_process(self, argv: Sequence[str], input: str | None
                        ) -> subprocess.CompletedProcess[str] | None:
        from channel import nftables
        lib, commands = nftables.load(), nftables.commands_of(list(argv), input)
        if lib is None or commands is None:
            return None
        try:
            with entered_netns(self.path):
                result = lib.run(commands)
        except OSError as err:
            raise NetnsError(f"{' '.join(argv)} in {self.path}: {err}") from err
        return subprocess.CompletedProcess(list(argv), result.returncode, result.stdout,
                                           result.stderr)

    def _fork(self, argv: Sequence[str], input: str | None) -> subprocess.CompletedProcess[str]:
        try:
            done = subprocess.run(["nsenter", f"--net={self.path}", *argv], input=input,
                                  capture_output=True, text=True, timeout=self.timeout_s)
        except (OSError, subprocess.TimeoutExpired) as err:
            raise NetnsError(f"{' '.join(argv)} in {self.path}: {err}") from err
        return done

    def rtnl(self) -> RtnlSocket:
        from channel.shaper.netlink import RtnlSocket

        return RtnlSocket.open(self.path)

    def nfnetlink(self, batch: bytes, what: str, last: int = 2) -> None:
        from channel.shaper import nfnetlink
        if not self.in_place():
            raise NetnsError(f"{what}: the namespace at {self.path} is gone")
        try:
            with entered_netns(self.path):
                nfnetlink.send(batch, what, last=last)
        except OSError as err:
            raise NetnsError(f"{err} (in {self.path})") from err

    def ifindex(self, ifname: str) -> int:
        with entered_netns(self.path):
            try:
                return socket.if_nametoindex(ifname)
            except OSError as err:
                raise NetnsError(f"no interface {ifname!r} in {self.path}") from err

    def interface_with(self, ip: str) -> str:
        with entered_netns(self.path):
            probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                for _, name in socket.if_nameindex():
                    if interface_ipv4(probe, name) == ip:
                        return name
            finally:
                probe.close()
        raise NetnsError(f"no interface with address {ip} in {self.path}")

    def in_place(self) -> bool:
        try:
            return os.stat(self.path).st_ino == self._inode
        except OSError:
            return False


def bridge_port(inside: Netns, ifname: str, bridge_side: Netns) -> Link:
    """The other end of the veth ``ifname`` of ``inside``, as ``bridge_side`` (where the bridge
    is) sees it: its name, ifindex and bridge (``Link.master``: 0 if on none). Read from the
    inside end's IFLA_LINK: the host-side names and indexes say nothing about which container
    they lead to."""
    try:
        rtnl = inside.rtnl()
        try:
            peer = rtnl.link(inside.ifindex(ifname)).peer
        finally:
            rtnl.close()
        outside = bridge_side.rtnl()
        try:
            return outside.link(peer)
        finally:
            outside.close()
    except OSError as err:
        raise NetnsError(f"the other end of {ifname} in {inside.path}: {err}") from err


def interface_ipv4(sock: socket.socket, ifname: str) -> str | None:
    """An interface's (first) IPv4 address in the caller's namespace, by ioctl on ``sock`` (any
    AF_INET socket): no netlink dump, no fork."""
    try:
        raw = fcntl.ioctl(sock.fileno(), SIOCGIFADDR, struct.pack("256s", ifname.encode()[:15]))
    except OSError:  # no IPv4 address (lo has one; a fresh veth may not)
        return None
    return socket.inet_ntoa(raw[20:24])
