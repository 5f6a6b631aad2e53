"""Programs run inside robot containers to measure what crossed the emulated network.

Each is Python source for the robot image's interpreter (``python -c SOURCE ARGS...``): an
unprivileged process, as the robots' own traffic is. Each prints one JSON line. Test support,
not product code.
"""

from __future__ import annotations

import textwrap

PYTHON = "/opt/rune/bin/python"  # the robot image's interpreter
PORT = 9000


def udp_bound(container, port: int) -> bool:
    """Whether a socket in ``container`` (a docker-py Container) is bound to UDP ``port``:
    a probe started detached has to be listening before anything is sent to it."""
    run = container.exec_run(["cat", "/proc/net/udp"])
    if run.exit_code != 0:
        return False
    # "  sl  local_address rem_address st ...": local_address is HEXIP:HEXPORT
    return any(line.split()[1].endswith(f":{port:04X}")
               for line in run.output.decode().splitlines()[1:] if line.split())

#: Echo every datagram on PORT back to its sender (runs until killed).
ECHO = textwrap.dedent(f"""
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("0.0.0.0", {PORT}))
    while True:
        data, addr = s.recvfrom(2048)
        s.sendto(data, addr)
""")

#: ARGS: DST COUNT INTERVAL_S. Timed 64-byte datagrams to DST's echo; RTT of each answered one.
PROBE = textwrap.dedent(f"""
    import json, socket, struct, sys, threading, time
    dst, count, interval = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rtt = {{}}
    def rx():
        s.settimeout(1.0)
        while True:
            try:
                data = s.recv(2048)
            except socket.timeout:
                return
            seq, t = struct.unpack("!Id", data[:12])
            rtt[seq] = (time.monotonic() - t) * 1e3
    th = threading.Thread(target=rx)
    start = time.monotonic()
    for i in range(count):
        while time.monotonic() < start + i * interval:
            time.sleep(0.0005)
        s.sendto(struct.pack("!Id", i, time.monotonic()) + bytes(52), (dst, {PORT}))
        if i == 0:
            th.start()
    th.join()
    v = sorted(rtt.values())
    print(json.dumps({{"sent": count, "received": len(v), "p50": v[len(v) // 2] if v else None}}))
""")

#: ARGS: PORT SECONDS. Count the datagrams and bytes that arrive on PORT for SECONDS after the
#: first; print the payload rate.
SINK = textwrap.dedent("""
    import json, socket, sys, time
    port, seconds = int(sys.argv[1]), float(sys.argv[2])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("0.0.0.0", port))
    s.settimeout(seconds + 10)
    got, first, last = 0, None, None
    try:
        while True:
            data = s.recv(2048)
            now = time.monotonic()
            first = first or now
            if now - first > seconds:
                break
            got += len(data)
            last = now
            s.settimeout(2.0)
    except socket.timeout:
        pass
    span = (last - first) if first and last and last > first else 0.0
    print(json.dumps({"bytes": got, "seconds": span,
                      "bps": got * 8 / span if span else 0.0}))
""")

#: ARGS: DST PORT RATE_BPS SECONDS SIZE. Offer RATE_BPS of SIZE-byte datagrams for SECONDS.
BLAST = textwrap.dedent("""
    import json, socket, sys, time
    dst, port, rate, seconds, size = (sys.argv[1], int(sys.argv[2]), float(sys.argv[3]),
                                      float(sys.argv[4]), int(sys.argv[5]))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gap, payload, sent, t0 = size * 8 / rate, bytes(size), 0, time.monotonic()
    while time.monotonic() - t0 < seconds:
        while time.monotonic() < t0 + sent * gap:
            time.sleep(0.0002)
        try:
            s.sendto(payload, (dst, port))
        except OSError:
            pass
        sent += 1
    print(json.dumps({"sent": sent}))
""")

#: ARGS: (LABEL IP)... Twenty datagrams to PORT + 100 of each IP, labelled; drops are said.
SEND_LABELLED = textwrap.dedent(f"""
    import socket, sys, time
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for _ in range(20):
        for label, ip in zip(sys.argv[1::2], sys.argv[2::2]):
            try:
                s.sendto(label.encode(), (ip, {PORT + 100}))
            except OSError as e:  # an nft drop on egress shows as EPERM here
                print(label, e)
        time.sleep(0.01)
""")

#: Append every labelled datagram that arrives on PORT + 100 to /tmp/received (until killed).
RECEIVE_LABELLED = textwrap.dedent(f"""
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("0.0.0.0", {PORT + 100}))
    with open("/tmp/received", "a") as out:
        while True:
            data, peer = s.recvfrom(2048)
            out.write(data.decode() + "\\n")
            out.flush()
""")

#: ARGS: COUNT DST... COUNT datagrams to each DST's echo (interleaved); the answers per DST.
REACH = textwrap.dedent(f"""
    import json, socket, sys, time
    count, dsts = int(sys.argv[1]), sys.argv[2:]
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for i in range(count):
        for dst in dsts:
            s.sendto(b"reach", (dst, {PORT}))
        time.sleep(0.02)
    got = dict.fromkeys(dsts, 0)
    s.settimeout(1.5)
    try:
        while True:
            data, (ip, _) = s.recvfrom(2048)
            if ip in got:
                got[ip] += 1
    except socket.timeout:
        pass
    print(json.dumps(got))
""")
