"""A forwarding robot's routing daemon (``network.routing: babel``): babeld on its experiment
interface.

The robots share one subnet on the experiment network, so the connected route reaches every
address directly, and what is out of radio range gets nothing. babeld fixes that: every robot
announces its own experiment address as a host route (babeld redistributes local addresses as
/32s, more specific than the subnet; the management address is never announced, or the
robots would reach the Map Manager through the experiment network), learns the others' from
its neighbours' hellos (IPv6 link-local multicast, which the per-receiver medium carries with
each receiver's own loss), and installs a /32 via the best next hop, by ETX (the interface is
declared wireless). The container has
``CAP_NET_ADMIN`` and IP forwarding for this (``rune_master.site.resources``); ICMP redirects
are off, so a relay never sends its senders straight to a robot they cannot hear.

babeld's own log goes to the space's log folder (``babeld.log``), collected with the rest.
"""

from __future__ import annotations

import contextlib
import ipaddress
import subprocess
from pathlib import Path

#: Seconds between hellos: babeld's wireless default is 4; a robot moves a metre in 2.
HELLO_INTERVAL_S = 1


def interface_with(ip: str) -> tuple[str, ipaddress.IPv4Interface]:
    """The interface holding ``ip`` and its address with prefix (``ip -o -4 addr``)."""
    shown = subprocess.run(["ip", "-o", "-4", "addr", "show"], capture_output=True, text=True,
                           check=True).stdout
    for line in shown.splitlines():
        fields = line.split()
        if len(fields) > 3 and fields[2] == "inet" and fields[3].split("/")[0] == ip:
            return fields[1], ipaddress.IPv4Interface(fields[3])
    raise RuntimeError(f"no interface holds {ip}")


def babel_command(ifname: str, subnet: ipaddress.IPv4Network, pidfile: str) -> list[str]:
    return ["babeld", "-I", pidfile, "-S", "", "-d", "0",
            "-C", f"redistribute local ip {subnet} ge 32 allow",
            "-C", "redistribute local deny",
            "-C", f"interface {ifname} type wireless hello-interval {HELLO_INTERVAL_S}"]


class Babel:
    """babeld for this robot, from :meth:`start` until :meth:`stop`."""

    def __init__(self, ip: str, log_dir: Path) -> None:
        self.ip = ip
        self.log_dir = log_dir
        self.process: subprocess.Popen | None = None

    def start(self) -> str:
        ifname, address = interface_with(self.ip)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        with open(self.log_dir / "babeld.log", "ab") as log:
            self.process = subprocess.Popen(
                babel_command(ifname, address.network, "/tmp/babeld.pid"),
                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        return ifname

    def routes(self) -> dict[str, str]:
        """Destination → next hop of the routes babeld has installed now."""
        shown = subprocess.run(["ip", "-4", "route", "show", "proto", "babel"],
                               capture_output=True, text=True).stdout
        found = {}
        for line in shown.splitlines():
            fields = line.split()
            if "via" in fields:
                found[fields[0].split("/")[0]] = fields[fields.index("via") + 1]
        return found

    def exit_code(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(OSError):
                self.process.kill()
            self.process.wait()
