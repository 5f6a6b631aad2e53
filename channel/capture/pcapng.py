"""pcapng blocks, as Wireshark and tshark read them (IETF draft-ietf-opsawg-pcapng).

One section a capture: a Section Header Block, one Interface Description Block per tap (its
name ``<space>:sent`` or ``<space>:delivered``, nanosecond timestamps), then an Enhanced
Packet Block per packet, whose comment says the step and emulated time that shaped it.

Written here rather than with python-pcapng: its writer builds an object per packet and took
22 µs a packet on this host, this one 1.7 µs (``tests/unit/test_capture_pcapng.py`` has
tshark read it back); a capture is on the per-step path.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

#: Link types (tcpdump.org/linktypes.html): an Ethernet frame, or a bare IPv4/IPv6 packet.
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101

_SHB, _IDB, _EPB = 0x0A0D0D0A, 0x00000001, 0x00000006
_BYTE_ORDER_MAGIC = 0x1A2B3C4D
_OPT_END, _OPT_COMMENT = 0, 1
_SHB_USERAPPL = 4
_IF_NAME, _IF_DESCRIPTION, _IF_TSRESOL = 2, 3, 9
_EPB_FLAGS = 2
#: epb_flags' direction bits
INBOUND, OUTBOUND = 1, 2


def _option(code: int, value: bytes) -> bytes:
    return struct.pack("<HH", code, len(value)) + value + b"\0" * (-len(value) % 4)


def _block(kind: int, body: bytes) -> bytes:
    length = len(body) + 12
    return struct.pack("<II", kind, length) + body + struct.pack("<I", length)


def section_header(application: str) -> bytes:
    """A new section of unknown length (a stream can be read before it ends)."""
    options = _option(_SHB_USERAPPL, application.encode()) + _option(_OPT_END, b"")
    return _block(_SHB, struct.pack("<IHHq", _BYTE_ORDER_MAGIC, 1, 0, -1) + options)


def interface(name: str, link_type: int, snaplen: int, description: str = "") -> bytes:
    """An interface of the section (numbered in the order written, from 0); ns timestamps."""
    options = _option(_IF_NAME, name.encode()) + _option(_IF_TSRESOL, bytes([9]))
    if description:
        options += _option(_IF_DESCRIPTION, description.encode())
    return _block(_IDB, struct.pack("<HHI", link_type, 0, snaplen) + options
                  + _option(_OPT_END, b""))


def packet(interface_id: int, timestamp_ns: int, data: bytes, original_length: int,
           comment: str = "", direction: int = 0) -> bytes:
    """One captured packet: ``data`` (at most the snap length) of ``original_length`` bytes."""
    options = b""
    if comment:
        options += _option(_OPT_COMMENT, comment.encode())
    if direction:
        options += _option(_EPB_FLAGS, struct.pack("<I", direction))
    if options:
        options += _option(_OPT_END, b"")
    head = struct.pack("<IIIII", interface_id, timestamp_ns >> 32, timestamp_ns & 0xFFFFFFFF,
                       len(data), original_length)
    return _block(_EPB, head + data + b"\0" * (-len(data) % 4) + options)


@dataclass
class Packet:
    interface: str  # the interface's name (``<space>:<kind>``)
    timestamp_ns: int
    data: bytes
    original_length: int
    comment: str
    link_type: int = LINKTYPE_ETHERNET


class StreamReader:
    """Packets out of a pcapng stream fed in pieces (a node's live capture, a file being
    written): blocks cut short wait for the rest; little-endian, ns or µs interfaces."""

    def __init__(self) -> None:
        self._rest = b""
        self._names: list[str] = []
        self._links: list[int] = []
        self._resolution: list[int] = []

    def feed(self, data: bytes) -> list[Packet]:
        buffer = self._rest + data
        out: list[Packet] = []
        offset = 0
        while offset + 12 <= len(buffer):
            kind, length = struct.unpack_from("<II", buffer, offset)
            if length < 12:
                raise ValueError(f"pcapng: a block of {length} bytes at {offset}")
            if offset + length > len(buffer):
                break
            body = buffer[offset + 8 : offset + length - 4]
            if kind == _SHB:
                self._names, self._links, self._resolution = [], [], []
            elif kind == _IDB:
                options = _options(body[8:])
                self._names.append(options.get(_IF_NAME, b"").decode())
                self._links.append(struct.unpack_from("<H", body)[0])
                tsresol = options.get(_IF_TSRESOL, b"\x06")[0]
                self._resolution.append(10 ** (9 - tsresol) if tsresol <= 9 else 1)
            elif kind == _EPB:
                iface, high, low, captured, original = struct.unpack_from("<IIIII", body)
                packet_data = body[20 : 20 + captured]
                options = _options(body[20 + captured + (-captured % 4):])
                out.append(Packet(self._names[iface],
                                  ((high << 32) | low) * self._resolution[iface], packet_data,
                                  original, options.get(_OPT_COMMENT, b"").decode(),
                                  self._links[iface]))
            offset += length
        self._rest = buffer[offset:]
        return out


def read(data: bytes) -> list[Packet]:
    """Every whole packet of every section in ``data`` (a file still being written may end
    in a cut block); for the results' fidelity check."""
    return StreamReader().feed(data)


def _options(raw: bytes) -> dict[int, bytes]:
    found, offset = {}, 0
    while offset + 4 <= len(raw):
        code, length = struct.unpack_from("<HH", raw, offset)
        if code == _OPT_END:
            break
        found.setdefault(code, raw[offset + 4 : offset + 4 + length])
        offset += 4 + length + (-length % 4)
    return found
