"""The capture's part of the summary: the model against the packets, pair by pair.

From ``capture.json`` (which robots, their addresses, the model's ΔQ of each captured pair at
every step: :mod:`rune_master.run.capture`) and ``capture.pcapng``: for every ordered pair of
captured robots, what the sender's sent tap holds for the receiver, what of it the receiver's
delivered tap holds, the delay measured between them, and the model's loss and delay at the
steps those packets were sent in (``channel.capture.fidelity``). The robots' own counters
(application ``sent``/``received`` per peer) go beside them, for the packets the robots
themselves counted.
"""

from __future__ import annotations

import json
from pathlib import Path

from channel.capture import pcapng
from channel.capture.fidelity import pair_counts, udp_destination_port
from runespace.messages import APPLICATION_PORT

CAPTURE_INFO = "capture.json"  # rune_master.run.capture writes it


def capture_summary(folder: Path, robots: dict[str, list[dict]]) -> dict | None:
    """None when the run captured nothing."""
    info_path = folder / CAPTURE_INFO
    if not info_path.exists():
        return None
    info = json.loads(info_path.read_text())
    packets = pcapng.read((folder / info["file"]).read_bytes())
    spaces = info["spaces"]
    model = info["model"]
    pairs = [(a, b) for a in spaces for b in spaces if a != b]
    counts = pair_counts(packets, info["addresses"], pairs)
    application = pair_counts(packets, info["addresses"], pairs,
                              only=lambda ip: udp_destination_port(ip) == APPLICATION_PORT)
    # the model per pair and step: a pair not linked at a step was cut there (loss 1)
    cut = {k: (1.0, 0.0) for k in model["steps"]}
    by_pair: dict[tuple[int, int], dict[int, tuple[float, float]]] = {}
    for k, linked in zip(model["steps"], model["linked"], strict=True):
        for i, j, loss, delay in linked:
            by_pair.setdefault((i, j), dict(cut))[k] = (loss, delay)
    out_pairs = []
    for a, b in pairs:
        by_step = by_pair.get((spaces.index(a), spaces.index(b)), cut)
        entry = counts[(a, b)].summary(by_step)
        if not entry["sent"]:
            continue
        app = application[(a, b)]
        # the robots' application datagrams: on the taps, and as the robots counted them
        entry["application"] = {"sent": app.sent, "delivered": app.delivered,
                                "robot_sent": _counter(robots.get(a, []), "sent", b),
                                "robot_received": _counter(robots.get(b, []), "received", a)}
        out_pairs.append(entry)
    return {"file": info["file"], "spaces": spaces, "taps": info["taps"],
            "snaplen": info["snaplen"], **info["stats"], "pairs": out_pairs}


def _counter(log: list[dict], name: str, peer: str) -> int:
    """A robot's own count of application datagrams to (or from) ``peer``, over its steps."""
    return sum(int((e.get(name) or {}).get(peer, 0)) for e in log if e.get("event") == "step")
