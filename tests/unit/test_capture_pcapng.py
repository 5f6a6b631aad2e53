"""The capture's pcapng blocks: tshark (Debian's, as Wireshark reads them) and our reader agree
on every interface's name, every packet's bytes, its nanosecond timestamp and its comment."""

from __future__ import annotations

import shutil
import struct
import subprocess
from pathlib import Path

import pytest

from channel.capture import pcapng

ETHER = b"\xff" * 6 + b"\x02\x00\x00\x00\x00\x02" + b"\x08\x00"


def udp_ip(src: int, dst: int, dport: int, payload: bytes) -> bytes:
    udp = struct.pack("!HHHH", 5000, dport, 8 + len(payload), 0) + payload
    return struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), src, 0, 64, 17, 0,
                       bytes([10, 0, 0, src]), bytes([10, 0, 0, dst])) + udp


def capture_file(tmp_path: Path) -> tuple[Path, list[tuple[int, int, bytes, int, str]]]:
    packets = []
    for k in range(40):
        data = udp_ip(2, 3, 7300 + k % 3, bytes([k]) * (k % 7 + 1))
        if k % 2:
            data = ETHER + data
        # odd lengths (padding), a snap length shorter than some packets
        packets.append((k % 2, 1_798_092_388_000_000_000 + k * 1_000_003, data[:40], len(data),
                        f"step={k // 4} t={k / 16:.3f}"))
    blob = (pcapng.section_header("rune-testbed tests")
            + pcapng.interface("rb01:sent", pcapng.LINKTYPE_RAW, 40, "rb01: what it sent")
            + pcapng.interface("rb02:delivered", pcapng.LINKTYPE_ETHERNET, 40))
    blob += b"".join(pcapng.packet(*p) for p in packets)
    path = tmp_path / "capture.pcapng"
    path.write_bytes(blob)
    return path, packets


def test_our_reader_gets_back_what_was_written(tmp_path: Path) -> None:
    path, packets = capture_file(tmp_path)
    got = pcapng.read(path.read_bytes())
    names = ("rb01:sent", "rb02:delivered")
    assert [(p.interface, p.timestamp_ns, p.data, p.original_length, p.comment) for p in got] \
        == [(names[i], ts, d, n, c) for i, ts, d, n, c in packets]
    # a file still being written ends in a cut block: what is whole is read
    assert len(pcapng.read(path.read_bytes()[:-7])) == len(packets) - 1


def test_tshark_reads_the_file_as_written(tmp_path: Path) -> None:
    tshark = shutil.which("tshark")
    assert tshark, "tshark missing: host/setup.sh installs Debian's"
    path, packets = capture_file(tmp_path)
    out = subprocess.run(
        [tshark, "-r", str(path), "-T", "fields", "-E", "separator=|", "-e",
         "frame.interface_name", "-e", "frame.time_epoch", "-e", "frame.comment", "-e",
         "udp.dstport", "-e", "frame.len", "-e", "frame.cap_len"],
        capture_output=True, text=True, check=True).stdout.splitlines()
    assert len(out) == len(packets)
    names = ("rb01:sent", "rb02:delivered")
    for line, (iface, ts, data, length, comment) in zip(out, packets, strict=True):
        name, epoch, note, port, frame_len, cap_len = line.split("|")
        assert name == names[iface] and note == comment
        assert epoch == f"{ts // 10**9}.{ts % 10**9:09d}", "nanosecond timestamps"
        assert (int(frame_len), int(cap_len)) == (length, len(data))
        assert int(port) == 7300 + packets.index((iface, ts, data, length, comment)) % 3


@pytest.mark.parametrize("length", [0, 1, 3, 4, 5])
def test_blocks_are_padded_to_32_bits(length: int) -> None:
    block = pcapng.packet(0, 1, b"x" * length, length, "c" * length)
    assert len(block) % 4 == 0
    assert struct.unpack_from("<I", block, 4)[0] == len(block) == \
        struct.unpack_from("<I", block, len(block) - 4)[0]
