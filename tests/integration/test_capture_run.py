"""A run with a capture, end to end: scenario 3 (ten robots) in fast mode, three robots
captured on both taps, with real containers on the sender-side shaper this kernel has.

What must hold (issue: see the packets): tshark reads the file the run leaves; per captured
pair, the sent tap holds exactly the application datagrams the sender counted for the
receiver, and the receiver's delivered tap exactly those it counted as received; every packet
names its step; and the summary sets the model's ΔQ beside what the packets measured.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import subprocess
from pathlib import Path

import pytest

from channel.capture import pcapng
from rune_master.run_command import run_scenario

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow]

CAPTURED = ("rb01", "rb02", "rb03")


def test_a_run_captures_what_its_robots_sent_and_received(
        repo_root, tmp_path, monkeypatch, docker_client, robot_image, root_user) -> None:
    monkeypatch.chdir(repo_root)
    code = asyncio.run(run_scenario(Path("scenarios/scenario3"), "fast", None, tmp_path,
                                    port=0, capture=["rb0[1-3]"]))
    (folder,) = tmp_path.glob("scenario3-*")
    summary = json.loads((folder / "summary.json").read_text())
    assert code == 0, summary["why"]
    capture = summary["capture"]
    assert capture["spaces"] == list(CAPTURED) and capture["taps"] == ["sent", "delivered"]
    path = folder / "capture.pcapng"
    packets = pcapng.read(path.read_bytes())
    assert len(packets) == capture["packets"] > 0
    tshark = shutil.which("tshark")
    assert tshark, "tshark missing: host/setup.sh installs Debian's"
    names = subprocess.run([tshark, "-r", str(path), "-T", "fields", "-e",
                            "frame.interface_name"], capture_output=True, text=True,
                           check=True).stdout.split()
    assert len(names) == len(packets)
    assert set(names) == {f"{r}:{k}" for r in CAPTURED for k in ("sent", "delivered")}
    assert all(p.comment.startswith("step=") for p in packets)
    pairs = {(p["sender"], p["receiver"]): p for p in capture["pairs"]}
    assert len(pairs) >= 2, "scenario 3's robots meet and talk"
    for (a, b), pair in pairs.items():
        app = pair["application"]
        print(f"\n{a}→{b}: {pair['sent']} sent, {pair['delivered']} delivered, "
              f"loss {pair['loss']} (model {pair.get('model')}); application {app}")
        assert app["sent"] == app["robot_sent"] > 0, f"{a}→{b}: the sent tap against {a}"
        assert app["delivered"] == app["robot_received"], f"{a}→{b}: delivered against {b}"
        assert pair["model"]["loss"] is not None
