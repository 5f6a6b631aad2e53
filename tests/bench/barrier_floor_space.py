"""The least a Python space can do per barrier step (``bench_barrier.py --native --python``):
16 bytes out to the C master of ``barrier_floor.c``, 16 bytes back, nothing imported but socket."""

import socket
import sys

sock = socket.create_connection(("127.0.0.1", int(sys.argv[1])))
sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
ARRIVE = b"arrive".ljust(16)
while True:
    sock.sendall(ARRIVE)
    reply = sock.recv(16)
    if not reply or reply.startswith(b"s"):  # "stop"
        break
