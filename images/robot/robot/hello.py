"""Hellos (``network.hello_hz``): every robot broadcasts a 100-byte datagram this often, as a
routing daemon's or a discovery protocol's hellos do, and counts the hellos it hears.

One frame, many receivers: the per-receiver medium gives each copy the ΔQ of its own pair, so
how many of a robot's hellos each neighbour heard is that pair's delivery, which the results
set against the model's (``rune_master.results.summary``). The broadcast goes to the
experiment subnet's broadcast address from the robot's experiment address; each robot sends
on its own phase (a hash of its name), so that a hundred robots do not all send in one step.
"""

from __future__ import annotations

import ipaddress
import socket
import zlib
from collections import Counter
from collections.abc import Mapping

from runespace.messages import HELLO_PORT

SIZE = 100
MAGIC = b"rune-hello"


class Hellos:
    """Sends this robot's hellos and counts the ones it hears, per sender."""

    def __init__(self, me: str, ip: str, prefix: int, hello_hz: float, step_s: float,
                 addresses: Mapping[str, str], port: int = HELLO_PORT) -> None:
        self.every = max(1, round(1.0 / (hello_hz * step_s)))  # steps between two hellos
        self.phase = zlib.crc32(me.encode()) % self.every
        self.payload = (MAGIC + me.encode()).ljust(SIZE, b"\0")[:SIZE]
        network = ipaddress.IPv4Network(f"{ip}/{prefix}", strict=False)
        self.to = (str(network.broadcast_address), port)
        self.names = {a: n for n, a in addresses.items()}
        self.heard: Counter[str] = Counter()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("", port))  # a broadcast is delivered to a socket bound to any address
        self.sock.setblocking(False)
        self.source = (ip, port)

    def step(self, k: int) -> dict[str, object]:
        """This step's hello, if due, and the hellos heard since the last step (for the log)."""
        fields: dict[str, object] = {}
        if k % self.every == self.phase:
            try:
                self.sock.sendto(self.payload, self.to)
                fields["hello_sent"] = 1
            except OSError:
                pass
        while True:
            try:
                data, (source, _) = self.sock.recvfrom(256)
            except (BlockingIOError, InterruptedError):
                break
            name = self.names.get(source)
            if name is not None and data.startswith(MAGIC) and source != self.source[0]:
                self.heard[name] += 1
        if self.heard:
            fields["hello_heard"] = dict(self.heard)
            self.heard.clear()
        return fields

    def close(self) -> None:
        self.sock.close()
