"""Watched flows (``network.flows``): a probe a step from a flow's source to its destination.

The probe is a UDP datagram to the destination's experiment address (``FLOW_PORT``), so it
takes whatever route the robots' routing daemon has installed: straight to a neighbour, or
through relays, each hop shaped on its own by the per-receiver medium. It carries the flow's
number, the step it was sent at and the sender's wall clock; the receiver logs, per probe, the
one-way delay (from the kernel's receive stamp; the robots of one engine share a clock) and
the hops it took (``IP_RECVTTL``: each router on the way takes one from the TTL the sender
set). The results turn these into
each flow's hop count, delivery and delay over emulated time (``rune_master.results``).
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Callable, Sequence

from runespace.messages import FLOW_PORT
from runespace.scenario import Flow

#: flow number, step sent, sender's wall clock (s)
PROBE = struct.Struct("!HId")
TTL = 64
IP_RECVTTL = getattr(socket, "IP_RECVTTL", 12)
IP_TTL_CMSG = getattr(socket, "IP_TTL", 2)
#: SO_TIMESTAMPNS (asm-generic/socket.h): the kernel's receive time, not the step's drain
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)

Log = Callable[..., None]


class FlowProbes:
    """One robot's part in the watched flows: the probes of the flows it sources, and what it
    received of the flows it is the destination of."""

    def __init__(self, me: str, ip: str, flows: Sequence[Flow], addresses: dict[str, str],
                 log: Log, port: int = FLOW_PORT) -> None:
        self.flows = list(flows)
        self.port = port
        self.log = log
        self.out = [(i, addresses[f.destination]) for i, f in enumerate(self.flows)
                    if f.source == me and f.destination in addresses]
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_TTL, TTL)
        self.sock.setsockopt(socket.IPPROTO_IP, IP_RECVTTL, 1)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.sock.bind((ip, port))
        self.sock.setblocking(False)

    def send(self, step: int) -> list[str]:
        """This step's probes; the flows they were sent on (a refused send is not sent)."""
        sent = []
        for i, ip in self.out:
            try:
                self.sock.sendto(PROBE.pack(i, step, time.time()), (ip, self.port))
            except OSError:  # no route yet (the routing daemon has not learned one)
                continue
            sent.append(self.flows[i].name)
        return sent

    def drain(self) -> list[list]:
        """Every probe that arrived: [flow, step sent, one-way delay ms, hops]."""
        got = []
        while True:
            try:
                data, ancillary, _, source = self.sock.recvmsg(64, 64)
            except (BlockingIOError, InterruptedError):
                return got
            now = time.time()
            for level, kind, d in ancillary:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = struct.unpack("=qq", d[:16])
                    now = sec + nsec / 1e9
            if len(data) != PROBE.size:
                self.log("flow_malformed", source=source[0], size=len(data))
                continue
            i, step, sent = PROBE.unpack(data)
            if i >= len(self.flows):
                self.log("flow_malformed", source=source[0], flow=i)
                continue
            ttl = next((struct.unpack("=i", d[:4])[0] for level, kind, d in ancillary
                        if level == socket.IPPROTO_IP and kind == IP_TTL_CMSG), None)
            hops = TTL - ttl + 1 if ttl is not None else None
            got.append([self.flows[i].name, step, round((now - sent) * 1e3, 3), hops])

    def close(self) -> None:
        self.sock.close()
