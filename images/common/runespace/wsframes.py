"""WebSocket data frames on the barrier's hot path, taken without the protocol object.

Every step each of 100+ spaces sends the master one small text frame and gets one back. On two
cores the per-frame work of the ``websockets`` Sans-I/O protocol (its generator-driven parser,
events and checks) was a large part of a barrier round on both sides (``make bench-barrier``).
So once a connection is open, complete final data frames are read and written here, and
everything else (the handshake, control frames, fragments, anything malformed or too large) is
handed to the protocol, byte for byte, frame by frame, so that its parser always starts at a
frame boundary and keeps doing what RFC 6455 asks (answering pings, closing, failing bad input).
"""

from __future__ import annotations

import os
import struct

from websockets.frames import Opcode

try:
    from websockets.speedups import apply_mask
except ImportError:  # a websockets built without its C extension
    from websockets.utils import apply_mask

_FIN = 0x80
_MASKED = 0x80
_DATA = (int(Opcode.TEXT), int(Opcode.BINARY))
_FINAL_DATA = frozenset(_FIN | op for op in _DATA)


def text_frame(payload: bytes, *, mask: bool) -> bytes:
    """One final text frame; clients mask (with a fresh key), servers do not."""
    n = len(payload)
    first, bit = _FIN | int(Opcode.TEXT), _MASKED if mask else 0
    if n < 126:
        header = bytes((first, bit | n))
    elif n < 1 << 16:
        header = struct.pack("!BBH", first, bit | 126, n)
    else:
        header = struct.pack("!BBQ", first, bit | 127, n)
    if not mask:
        return header + payload
    key = os.urandom(4)
    return header + key + apply_mask(payload, key)


class FrameSplitter:
    """Cut a connection's incoming bytes into frames: final data frames of the expected masking
    are taken here, every other frame is passed on whole for the protocol to parse.

    :meth:`feed` returns ``(True, payload)`` (unmasked) or ``(False, bytes for the protocol)``
    in stream order; an incomplete frame waits for more bytes. A frame larger than
    ``max_size`` hands this and all later bytes to the protocol, which fails the connection.
    """

    def __init__(self, *, masked: bool, max_size: int) -> None:
        self.masked = masked
        self.max_size = max_size
        self._buffer = bytearray()
        self._passing = False  # everything goes to the protocol from now on

    def feed(self, data: bytes) -> list[tuple[bool, bytes]]:
        if self._passing:
            return [(False, data)]
        n = len(data) - (6 if self.masked else 2)
        if not self._buffer and 0 <= n < 126 and data[0] in _FINAL_DATA \
                and data[1] == (_MASKED | n if self.masked else n):
            # the barrier's every message: one small final frame, the whole of what was read
            if self.masked:
                return [(True, apply_mask(data[6:], data[2:6]))]
            return [(True, data[2:])]
        self._buffer += data
        out: list[tuple[bool, bytes]] = []
        buffer, at, end = self._buffer, 0, len(self._buffer)
        while end - at >= 2:
            first, second = buffer[at], buffer[at + 1]
            n, head = second & 0x7F, 2
            if n == 126:
                if end - at < 4:
                    break
                n, head = struct.unpack_from("!H", buffer, at + 2)[0], 4
            elif n == 127:
                if end - at < 10:
                    break
                n, head = struct.unpack_from("!Q", buffer, at + 2)[0], 10
            if n > self.max_size:
                self._passing = True
                out.append((False, bytes(buffer[at:])))
                at = end
                break
            key = head
            if second & _MASKED:
                head += 4
            if end - at < head + n:
                break
            frame_end = at + head + n
            fast = ((first & 0xF0) == _FIN and (first & 0x0F) in _DATA
                    and bool(second & _MASKED) == self.masked)
            if not fast:
                out.append((False, bytes(buffer[at:frame_end])))
            elif self.masked:
                out.append((True, apply_mask(bytes(buffer[at + head:frame_end]),
                                             bytes(buffer[at + key:at + head]))))
            else:
                out.append((True, bytes(buffer[at + head:frame_end])))
            at = frame_end
        del buffer[:at]
        return out
