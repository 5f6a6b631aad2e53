"""The summary's capture part from a results folder: per pair, the packets against the model
(cut steps count as loss 1) and against the robots' own counters."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from channel.capture import pcapng
from rune_master.results.capture import capture_summary

A, B = "10.9.0.2", "10.9.0.3"
ETHER = b"\x02" * 6 + b"\x02\x00\x00\x00\x00\x02" + b"\x08\x00"


def datagram(seq: int, port: int = 7200) -> bytes:
    payload = seq.to_bytes(4, "big") * 8
    udp = struct.pack("!HHHH", 5000, port, 8 + len(payload), 0) + payload
    return struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), seq, 0, 64, 17, 0,
                       bytes(map(int, A.split("."))), bytes(map(int, B.split(".")))) + udp


def test_pairs_against_the_model_and_the_robots_counters(tmp_path: Path) -> None:
    blob = (pcapng.section_header("t") + pcapng.interface("a:sent", pcapng.LINKTYPE_RAW, 128)
            + pcapng.interface("b:delivered", pcapng.LINKTYPE_ETHERNET, 128))
    for seq in range(20):  # steps 0-9 linked at 20 % loss, 10-19 cut; the first 4 delivered
        step = seq
        ip = datagram(seq)
        blob += pcapng.packet(0, seq * 10**6, ip, len(ip), f"step={step} t=0")
        if seq < 4:
            blob += pcapng.packet(1, seq * 10**6 + 5 * 10**6, ETHER + ip, len(ip) + 14,
                                  f"step={step} t=0")
    (tmp_path / "capture.pcapng").write_bytes(blob)
    linked = [[[0, 1, 0.2, 5.0]] if k < 10 else [] for k in range(20)]
    (tmp_path / "capture.json").write_text(json.dumps({
        "file": "capture.pcapng", "spaces": ["a", "b"], "taps": ["sent", "delivered"],
        "snaplen": 128, "addresses": {"a": A, "b": B},
        "stats": {"packets": 24, "bytes": 1000, "cpu_s": 0.01, "interfaces": {}},
        "model": {"steps": list(range(20)), "linked": linked}}))
    robots = {"a": [{"event": "step", "sent": {"b": 20}}],
              "b": [{"event": "step", "received": {"a": 3}}, {"event": "step",
                                                               "received": {"a": 1}}]}
    summary = capture_summary(tmp_path, robots)
    assert summary is not None and summary["packets"] == 24
    (pair,) = summary["pairs"]
    assert (pair["sender"], pair["receiver"], pair["sent"], pair["delivered"]) == ("a", "b", 20, 4)
    assert pair["model"]["loss"] == pytest.approx((10 * 0.2 + 10 * 1.0) / 20)
    assert pair["model"]["delay_ms"] == 5.0
    assert pair["delay_ms"]["median"] == pytest.approx(5.0)
    assert pair["application"] == {"sent": 20, "delivered": 4, "robot_sent": 20,
                                   "robot_received": 4}


def test_a_run_without_a_capture_has_none(tmp_path: Path) -> None:
    assert capture_summary(tmp_path, {}) is None
