"""The scheduler's control protocol: shared by the master's client and the scheduler process.

SOCK_SEQPACKET, one message per datagram, big-endian:
``A slot:u16 queue:u16 path`` → ``a slot:u16 error``; ``U slot:u16 seq:u32 n:u16`` + n ×
``ip:4s loss_ppm:u32 delay_us:u32 jitter_us:u32``; ``D slot:u16`` → ``d slot:u16 error``;
``M count:u32`` + count × ``slot:u16 ip:4s loss_ppm:u32 delay_us:u32 jitter_us:u32`` (a
whole step, every sender); ``S seq:u32`` → ``s seq:u32`` (a fence: sent after everything
before it was applied);
``T`` → ``t json`` (counters);
``B queue:u16 path`` → ``b 0xffff:u16 error`` (the medium's one queue, in the bridge's
namespace); ``P slot:u16 ifindex:u32`` → ``p slot:u16 error`` (a medium sender's bridge port:
its rows' ``ip`` is the receiving port's ifindex, four bytes big-endian).
EOF on the control socket ends the process.
"""

from __future__ import annotations

import struct

ENTRY = struct.Struct("!4sIII")
UPDATE_HEAD = struct.Struct("!cHIH")
CONTROL_BUFFER = 16 << 20

Entry = tuple[bytes, int, int, int]
#: ``M count:u32`` + count × ``slot:u16 ip:4s loss_ppm:u32 delay_us:u32 jitter_us:u32``: one
#: step's changes for every sender in one message.
MANY_HEAD = struct.Struct("!cI")
MANY_ENTRY = struct.Struct("!H4sIII")


def encode_update(slot: int, seq: int, entries: list[Entry]) -> bytes:
    """One table update: (ip, loss_ppm, delay_us, jitter_us) for some pairs of one slot."""
    return UPDATE_HEAD.pack(b"U", slot, seq, len(entries)) + b"".join(
        ENTRY.pack(*e) for e in entries
    )


def decode_update(message: bytes) -> tuple[int, int, list[Entry]]:
    _, slot, seq, n = UPDATE_HEAD.unpack_from(message)
    body = memoryview(message)[UPDATE_HEAD.size :]
    if len(body) != n * ENTRY.size:
        raise ValueError(f"update for slot {slot}: {n} entries but {len(body)} bytes")
    return slot, seq, list(ENTRY.iter_unpack(body))


def decode_many(message: bytes) -> list[tuple[int, bytes, int, int, int]]:
    _, n = MANY_HEAD.unpack_from(message)
    body = memoryview(message)[MANY_HEAD.size :]
    if len(body) != n * MANY_ENTRY.size:
        raise ValueError(f"step update: {n} entries but {len(body)} bytes")
    return list(MANY_ENTRY.iter_unpack(body))
