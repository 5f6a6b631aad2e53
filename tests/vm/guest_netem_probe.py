"""Guest side of the netem smoke test: two netns, a veth, HTB + a netem leaf, then ICMP pings.

Runs inside the netem VM (``run_in_vm``) as root. Why this shape: it is the smallest setup that
shows the VM's kernel really runs netem the way the shaper backend will use it (an HTB class per
destination, a netem leaf under it, a u32 filter on the destination address), and it measures
packets rather than reading the configuration back. The far side's replies come from the kernel
(ICMP echo), so no user-space echo server adds its own scheduling delay. Standard library only,
so the interpreter starts fast in the emulator.

Usage: python guest_netem_probe.py DELAY_MS LOSS_PCT COUNT INTERVAL_MS [RATE_KBIT]
Prints one JSON object: {"rtt_ms": [...], "sent": N, "lost": N, "unshaped_rtt_ms": [...],
"unshaped_sent": N, "qdisc": "...", "kernel": "...", "clocksource": "..."}. ``rtt_ms`` holds one
value per answered probe to the shaped address, in send order; ``unshaped_rtt_ms`` the same for
a second address of b that the u32 filter leaves in HTB's default class (no netem). With
RATE_KBIT, that default class is limited to it and UDP datagrams of UDP_PAYLOAD bytes are
offered at twice the rate for RATE_S seconds: "udp_goodput_bps" is the payload rate received
after the first RATE_WARMUP_S (HTB's initial burst); HTB counts Ethernet frames, so the
expected value is rate · UDP_PAYLOAD / (UDP_PAYLOAD + 42).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import select
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

CLONE_NEWNET = 0x40000000
ADDR_A, ADDR_B, ADDR_B_UNSHAPED = "10.99.0.1", "10.99.0.2", "10.99.0.3"
ICMP_ECHO_REQUEST, ICMP_ECHO_REPLY = 8, 0
DRAIN_S = 1.0
UDP_PAYLOAD, UDP_PORT = 1000, 9000
RATE_S, RATE_WARMUP_S = 3.0, 0.5
CLOCKSOURCE = "/sys/devices/system/clocksource/clocksource0/current_clocksource"


def enter_netns(name: str) -> None:
    """Move this thread (and processes it forks from now on) into network namespace ``name``."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/run/netns/{name}", os.O_RDONLY)
    try:
        if libc.setns(fd, CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns({name}): {os.strerror(err)}")
    finally:
        os.close(fd)


def batch(tool: str, lines: list[str]) -> str:
    """Run ``ip -batch -`` or ``tc -batch -`` with ``lines``; a failure raises with tool output."""
    proc = subprocess.run([tool, "-batch", "-"], input="\n".join(lines) + "\n",
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{tool} -batch failed ({proc.returncode}): {proc.stderr.strip()}")
    return proc.stdout


def build_pair(delay_ms: float, loss_pct: float, rate_kbit: float) -> str:
    """Namespaces a and b joined by veth va–vb; netem on a's egress towards b. Returns tc -s."""
    batch("ip", ["netns add a", "netns add b",
                 "link add va netns a type veth peer name vb netns b"])
    enter_netns("b")
    batch("ip", [f"addr add {ADDR_B}/24 dev vb", f"addr add {ADDR_B_UNSHAPED}/24 dev vb",
                 "link set vb up", "link set lo up"])
    enter_netns("a")
    batch("ip", [f"addr add {ADDR_A}/24 dev va", "link set va up", "link set lo up"])
    batch("tc", [
        "qdisc add dev va root handle 1: htb default 99",
        "class add dev va parent 1: classid 1:10 htb rate 1gbit",
        f"class add dev va parent 1: classid 1:99 htb rate {rate_kbit}kbit ceil {rate_kbit}kbit",
        f"qdisc add dev va parent 1:10 handle 10: netem delay {delay_ms}ms loss {loss_pct}%",
        f"filter add dev va parent 1: protocol ip prio 1 u32 match ip dst {ADDR_B}/32 "
        "flowid 1:10",
    ])
    return subprocess.run(["tc", "qdisc", "show", "dev", "va"], capture_output=True,
                          text=True, check=True).stdout


def checksum(data: bytes) -> int:
    """RFC 1071 Internet checksum."""
    if len(data) % 2:
        data += b"\0"
    total = sum(struct.unpack(f"!{len(data) // 2}H", data))
    total = (total >> 16) + (total & 0xFFFF)
    total += total >> 16
    return ~total & 0xFFFF


def echo_request(ident: int, seq: int) -> bytes:
    payload = b"netemvm-probe".ljust(32, b".")
    header = struct.pack("!BBHHH", ICMP_ECHO_REQUEST, 0, 0, ident, seq)
    csum = checksum(header + payload)
    return struct.pack("!BBHHH", ICMP_ECHO_REQUEST, 0, csum, ident, seq) + payload


def parse_reply(packet: bytes, ident: int) -> int | None:
    """Sequence number of an echo reply to ``ident`` in a raw IPv4 packet, else None."""
    ihl = (packet[0] & 0x0F) * 4
    icmp_type, _, _, rid, seq = struct.unpack("!BBHHH", packet[ihl:ihl + 8])
    return seq if icmp_type == ICMP_ECHO_REPLY and rid == ident else None


def ping(dest: str, count: int, interval_s: float) -> dict[int, float]:
    """Send ``count`` echo requests to ``dest`` ``interval_s`` apart; RTT in ms per answer."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_ICMP)
    ident = os.getpid() & 0xFFFF
    sent_at: dict[int, int] = {}
    rtt_ms: dict[int, float] = {}
    start = time.monotonic_ns()
    next_send, seq = start, 0
    deadline = None
    while True:
        now = time.monotonic_ns()
        if seq < count and now >= next_send:
            sent_at[seq] = time.monotonic_ns()
            sock.sendto(echo_request(ident, seq), (dest, 0))
            seq += 1
            next_send += int(interval_s * 1e9)
            if seq == count:
                deadline = time.monotonic_ns() + int(DRAIN_S * 1e9)
            continue
        wake = next_send if seq < count else deadline
        if deadline is not None and now >= deadline:
            return rtt_ms
        ready, _, _ = select.select([sock], [], [], max(0.0, (wake - now) / 1e9))
        if ready:
            packet = sock.recv(2048)
            got = time.monotonic_ns()
            rseq = parse_reply(packet, ident)
            if rseq is not None and rseq in sent_at and rseq not in rtt_ms:
                rtt_ms[rseq] = (got - sent_at[rseq]) / 1e6


def udp_goodput(rate_kbit: float) -> float:
    """Offer UDP at twice ``rate_kbit`` from a to b's unshaped address; received payload bit/s.

    The receiving socket is made in b, the sending one in a (this thread is in a afterwards);
    one loop paces the sender and drains the receiver, so no second thread competes for the
    GIL.
    """
    enter_netns("b")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    rx.bind((ADDR_B_UNSHAPED, UDP_PORT))
    rx.setblocking(False)
    enter_netns("a")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setblocking(False)  # a blocking send would wait for HTB and starve the receiver
    payload, offered_pps = b"u" * UDP_PAYLOAD, 2 * rate_kbit * 1000 / (8 * UDP_PAYLOAD)
    start, sent, in_window = time.monotonic(), 0, 0
    while (now := time.monotonic() - start) < RATE_S:
        if sent < now * offered_pps:
            with contextlib.suppress(OSError):  # full socket buffer or qdisc: dropped
                tx.sendto(payload, (ADDR_B_UNSHAPED, UDP_PORT))
            sent += 1
            continue
        select.select([rx], [], [], 0.0005)
        while True:
            try:
                rx.recv(2048)
            except BlockingIOError:
                break
            in_window += time.monotonic() - start >= RATE_WARMUP_S
    return in_window * UDP_PAYLOAD * 8 / (RATE_S - RATE_WARMUP_S)


def main(argv: list[str]) -> None:
    delay_ms, loss_pct = float(argv[0]), float(argv[1])
    count, interval_ms = int(argv[2]), float(argv[3])
    rate_kbit = float(argv[4]) if len(argv) > 4 else None
    qdisc = build_pair(delay_ms, loss_pct, rate_kbit or 1e6)
    rtt = ping(ADDR_B, count, interval_ms / 1000.0)
    unshaped = ping(ADDR_B_UNSHAPED, max(1, count // 4), interval_ms / 1000.0)
    print(json.dumps({
        "rtt_ms": [rtt[s] for s in sorted(rtt)], "sent": count, "lost": count - len(rtt),
        "unshaped_rtt_ms": [unshaped[s] for s in sorted(unshaped)],
        "unshaped_sent": max(1, count // 4),
        "udp_goodput_bps": None if rate_kbit is None else udp_goodput(rate_kbit),
        "qdisc": qdisc, "kernel": os.uname().release,
        "clocksource": Path(CLOCKSOURCE).read_text().strip(),
    }))


if __name__ == "__main__":
    main(sys.argv[1:])
