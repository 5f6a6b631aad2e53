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
import tempfile
import time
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
    assert (folder / "capture.png").exists(), "the model against the packets, as a plot"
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


LONG_RUN = """
name: long
environment: {preset: indoor}
mode: fast
time_limit_s: 3000
robots:  # side by side, 8 m apart, for a kilometre: connected, and far from arriving
  - {id: rb01, priority: 1, source: [0.0, 0.0], destination: [0.0, 1000.0]}
  - {id: rb02, priority: 2, source: [8.0, 0.0], destination: [8.0, 1000.0]}
capture:
  spaces: ["rb*"]
"""


def _read_stream(client, url: str, want_packets: int, timeout_s: float) -> bytes:
    """Read a live capture until it holds ``want_packets`` packets (or the time is up), then
    go away in the middle of the stream."""
    got = b""
    deadline = time.monotonic() + timeout_s
    with client.stream("GET", url) as response:
        assert response.status_code == 200, response.read()
        assert response.headers["content-type"] == "application/x-pcapng"
        for chunk in response.iter_bytes():
            got += chunk
            if len(pcapng.read(got)) >= want_packets or time.monotonic() > deadline:
                break
    return got


def test_the_live_stream_is_pcapng_and_a_reader_that_goes_away_leaves_the_run_alone(master):
    from rune_text import rune_definition
    from waiting import wait_for

    client, _, _ = master
    body = {"scenario_text": LONG_RUN, "definition_text": rune_definition({"rb[01-02]": "local"})}
    exp = client.post("/v1/experiments", json=body).json()["id"]
    client.post(f"/v1/experiments/{exp}/start")
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= 2, 120, "steps")
    everything = _read_stream(client, f"/v1/experiments/{exp}/capture", 20, 60)
    just_rb02 = _read_stream(client, f"/v1/experiments/{exp}/capture?spaces=rb02", 10, 60)
    refused = client.get(f"/v1/experiments/{exp}/capture?spaces=rb09")
    assert refused.status_code == 422 and "rb09" in refused.text and "spaces" in refused.text
    for blob, names in ((everything, {"rb01:sent", "rb01:delivered", "rb02:sent",
                                      "rb02:delivered"}),
                        (just_rb02, {"rb02:sent", "rb02:delivered"})):
        assert blob[:4] == b"\x0a\x0d\x0d\x0a", "a section header first"
        packets = pcapng.read(blob)
        assert packets and {p.interface for p in packets} <= names
        assert all(p.comment.startswith("step=") for p in packets)
        with tempfile.NamedTemporaryFile(suffix=".pcapng") as f:  # tshark reads it too
            f.write(blob)
            f.flush()
            out = subprocess.run([shutil.which("tshark") or "tshark", "-r", f.name],
                                 capture_output=True, text=True)
            assert out.returncode == 0, out.stderr
    # both readers went away mid-stream: the run steps on, and ends as asked
    step = client.get(f"/v1/experiments/{exp}").json()["step"]
    wait_for(lambda: client.get(f"/v1/experiments/{exp}").json()["step"] >= step + 20, 60,
             "steps after the readers left")
    client.post(f"/v1/experiments/{exp}/stop")
    final = wait_for(lambda: (s := client.get(f"/v1/experiments/{exp}").json())["state"]
                     in ("stopped", "failed") and s, 120, "the run to stop")
    assert final["state"] == "stopped", final
    summary = json.loads((Path(final["results"]) / "summary.json").read_text())
    assert summary["capture"]["packets"] > len(pcapng.read(everything))
