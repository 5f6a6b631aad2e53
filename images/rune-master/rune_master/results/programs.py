"""What the unmodified programs of free-running spaces printed, read against the model.

A free-running space's log is its program's output, ``<space>/output.log`` (each line stamped
by the engine, ``2026-12-24T10:00:00.123456789Z text``), and ``exit.json``. Two kinds of program the
shipped examples run are read here, by what their output looks like (no space says what it
runs):

* iperf3 (``scenarios/free-iperf3``): the per-second reports of a UDP test, the client's (what
  was offered) and the server's (what arrived, and how many datagrams were lost). Against the
  watched pair's ΔQ (the master's step events, ``link``), step by step in wall time: a second
  should carry ``min(offered, bandwidth) · (1 − loss)``.
* the state examples (``scenarios/free-mqtt`` over MQTT, ``scenarios/free-ros2`` over ROS 2):
  each publisher's ``sent <seq> <t> <x> <y>`` lines, and the base's subscriber's
  ``robots/<id> {"seq": …}`` lines; a message is delivered
  when its sequence number arrived, and the distance is the publisher's from the base when it
  was sent (the Map Manager's ground truth, ``free_at``).
"""

from __future__ import annotations

import datetime as dt
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

#: The engine's stamp before each line of a program's output.
_STAMP = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d)(?:\.(\d+))?Z (.*)$")
_UNITS = {"": 1.0, "K": 1e3, "M": 1e6, "G": 1e9}
_BYTES = {"Bytes": 1, "KBytes": 1024, "MBytes": 1024**2, "GBytes": 1024**3}
#: iperf3's interval line, UDP: the server's ends in jitter and lost/total, the client's in
#: the datagrams sent.
_INTERVAL = (r"^\[\s*\d+\]\s+([\d.]+)-([\d.]+)\s+sec\s+([\d.]+)\s+(\w?Bytes)\s+([\d.]+)\s+"
             r"(\w?)bits/sec\s+")
_SERVER = re.compile(_INTERVAL + r"([\d.]+)\s+ms\s+(-?\d+)/(\d+)\s+\(.*\)\s*$")
_CLIENT = re.compile(_INTERVAL + r"(\d+)\s*$")
#: Longer than this, an iperf3 line is the test's total, not one of its intervals.
_INTERVAL_MAX_S = 1.5


def program_output(logs: Path, space: str) -> list[tuple[float, str]]:
    """A free-running space's output lines, each with its wall time (s since the epoch)."""
    found = sorted((logs / space).rglob("output.log")) if (logs / space).is_dir() else []
    if not found:
        return []
    out = []
    for raw in found[0].read_text(encoding="utf-8", errors="replace").splitlines():
        m = _STAMP.match(raw)
        if m is None:
            continue
        stamp = dt.datetime.fromisoformat(m[1]).replace(tzinfo=dt.UTC).timestamp()
        out.append((stamp + float(f"0.{m[2] or 0}"), m[3]))
    return out


@dataclass(frozen=True)
class Interval:
    """One second of an iperf3 test, as its report line says it; wall times (s)."""

    start: float
    end: float
    rate_bps: float
    lost: int | None = None  # the server's: datagrams lost, of ``total`` (sequence gaps)
    total: int | None = None


def iperf3_intervals(lines: list[tuple[float, str]]) -> tuple[list[Interval], str]:
    """The per-second reports of the output's iperf3 UDP tests, and which side printed them
    (``server``, ``client``, or ``""`` when the output holds none). A line is stamped when
    the interval ended."""
    server, client = [], []
    for wall, text in lines:
        if "sender" in text or "receiver" in text:
            continue
        if m := _SERVER.match(text):
            kind, found = server, m
        elif m := _CLIENT.match(text):
            kind, found = client, m
        else:
            continue
        t0, t1 = float(found[1]), float(found[2])
        if t1 - t0 <= 0 or t1 - t0 > _INTERVAL_MAX_S:
            continue
        rate = float(found[5]) * _UNITS[found[6]]
        lost, total = (int(found[8]), int(found[9])) if kind is server else (None, None)
        kind.append(Interval(wall - (t1 - t0), wall, rate, lost, total))
    if server:
        return server, "server"
    return client, "client" if client else ""


def _watched_steps(master: list[dict]) -> tuple[tuple[str, str] | None, list[dict]]:
    watch = next(((e["src"], e["dst"]) for e in master if e.get("event") == "link_watch"), None)
    steps = [e for e in master if e.get("event") == "step" and "link" in e and "wall" in e]
    return watch, steps


#: What a UDP datagram's payload travels in on the experiment network: UDP, IPv4, Ethernet
#: headers (the shaper's rate counts the frame; iperf3's, the payload).
FRAME_OVERHEAD_B = 8 + 20 + 14
#: How far a second's edges may sit from where the steps' wall times put them (the engine
#: stamps a line as it reads it; a step's ΔQ reaches the shaper within the step).
ALIGNMENT_S = 0.25


def _model(iv: Interval, steps: list[dict], step_s: float, offered: float, payload_b: float,
           shift: float) -> tuple[float, float, float] | None:
    """(rate, loss, bandwidth) the steps' ΔQ gives the second ``iv`` moved by ``shift``."""
    a0, a1 = iv.start + shift, iv.end + shift
    held = []
    for e in steps:
        overlap = min(e["wall"] + step_s, a1) - max(e["wall"], a0)
        if overlap > 0:
            held.append((overlap, e["link"]))
    if not held:
        return None
    weight = sum(w for w, _ in held)
    share = payload_b / (payload_b + FRAME_OVERHEAD_B)
    rate = sum(w * min(offered, q["bandwidth_bps"] * share) * (1 - q["loss"])
               for w, q in held if q["linked"]) / weight
    loss = sum(w * (q["loss"] if q["linked"] else 1.0) for w, q in held) / weight
    bandwidth = sum(w * q["bandwidth_bps"] * q["linked"] for w, q in held) / weight
    return rate, loss, bandwidth


def expected_intervals(received: list[Interval], offered: list[Interval], master: list[dict],
                       step_s: float) -> list[dict]:
    """Each second the server reported, beside what the model says of it: the steps' ΔQ in
    force during it (a step's ΔQ holds from its record to the next one's), weighted by how
    much of the second each held, a payload rate of ``min(offered, bandwidth) · (1 − loss)``.
    The ``*_lo``/``*_hi`` bounds are the same with the second moved by ±``ALIGNMENT_S``:
    where the model changes fast, where its edges fall matters, and this is how much.
    ``offered`` is the client's rate as the test began (later seconds it may send less: a
    full queue holds its socket back)."""
    _, steps = _watched_steps(master)
    if not offered or not steps:
        return []
    first = sorted(o.rate_bps for o in offered[:5])
    nominal = first[len(first) // 2]
    out = []
    for iv in received:
        got = (iv.total or 0) - (iv.lost or 0)
        payload = iv.rate_bps / 8 * (iv.end - iv.start) / got if got > 0 else 1000.0
        models = [m for shift in (-ALIGNMENT_S, 0.0, ALIGNMENT_S)
                  if (m := _model(iv, steps, step_s, nominal, payload, shift)) is not None]
        centre = _model(iv, steps, step_s, nominal, payload, 0.0)
        if centre is None:
            continue
        out.append({"start": iv.start, "end": iv.end, "rate_bps": iv.rate_bps,
                    "lost": iv.lost, "total": iv.total, "offered_bps": nominal,
                    "model_rate_bps": centre[0], "model_loss": centre[1],
                    "model_bandwidth_bps": centre[2],
                    "model_rate_lo": min(m[0] for m in models),
                    "model_rate_hi": max(m[0] for m in models),
                    "model_loss_lo": min(m[1] for m in models),
                    "model_loss_hi": max(m[1] for m in models),
                    "model_bandwidth_lo": min(m[2] for m in models)})
    return out


def _sent(lines: list[tuple[float, str]]) -> dict[int, tuple[float, float, float]]:
    """A publisher's ``sent <seq> <t> <x> <y>`` lines: seq → (emulated t, x, y)."""
    out = {}
    for _, text in lines:
        parts = text.split()
        if len(parts) >= 5 and parts[0] == "sent":
            try:
                out[int(parts[1])] = (float(parts[2]), float(parts[3]), float(parts[4]))
            except ValueError:
                continue
    return out


def _received(lines: list[tuple[float, str]]) -> dict[str, set[int]]:
    """The subscriber's ``robots/<id> <json>`` lines: id → the sequence numbers that came."""
    out: dict[str, set[int]] = {}
    for _, text in lines:
        topic, _, payload = text.partition(" ")
        if not topic.startswith("robots/"):
            continue
        try:
            out.setdefault(topic.removeprefix("robots/"), set()).add(int(json.loads(payload)
                                                                         ["seq"]))
        except (ValueError, KeyError, TypeError):
            continue
    return out


def state_delivery(outputs: dict[str, list[tuple[float, str]]], base: tuple[float, float]
                  ) -> dict[str, list[dict]]:
    """Per publisher, every message it sent: its distance from the base then, and whether
    the base's subscriber got it; ``{}`` when no output holds a subscriber's lines."""
    received: dict[str, set[int]] = {}
    for lines in outputs.values():
        for robot, seqs in _received(lines).items():
            received.setdefault(robot, set()).update(seqs)
    if not received:
        return {}
    out = {}
    for space, lines in outputs.items():
        sent = _sent(lines)
        if sent:
            got = received.get(space, set())
            out[space] = [{"seq": s, "t": t, "distance_m": math.dist((x, y), base),
                           "delivered": s in got} for s, (t, x, y) in sorted(sent.items())]
    return out


def delivery_by_distance(messages: list[dict], bin_m: float = 2.0) -> list[dict]:
    """Messages binned by distance: [{"from_m", "to_m", "sent", "delivered"}], nearest first."""
    bins: dict[int, list[int]] = {}
    for m in messages:
        b = bins.setdefault(int(m["distance_m"] // bin_m), [0, 0])
        b[0] += 1
        b[1] += bool(m["delivered"])
    return [{"from_m": k * bin_m, "to_m": (k + 1) * bin_m, "sent": s, "delivered": d}
            for k, (s, d) in sorted(bins.items())]


def programs_summary(logs: Path, scenario: dict, master: list[dict], step_s: float) -> dict:
    """What the free-running spaces' programs measured: ``iperf3`` (per server: its seconds
    beside the model's) and ``delivery`` (per publisher of state to a base: messages by distance
    from it)."""
    free = [r for r in scenario.get("robots", []) if r.get("free")]
    outputs = {r["id"]: program_output(logs, r["id"]) for r in free}
    out: dict = {}
    watch, _ = _watched_steps(master)
    iperf: dict = {}
    for space, lines in outputs.items():
        intervals, side = iperf3_intervals(lines)
        if side != "server":
            continue
        offered = next((iv for other, other_lines in outputs.items() if other != space
                        for iv, s in [iperf3_intervals(other_lines)] if s == "client"), [])
        modelled = watch is not None and watch[1] == space
        seconds = expected_intervals(intervals, offered, master, step_s) if modelled else []
        iperf[space] = {"seconds": len(intervals), "pair": list(watch) if modelled else None,
                        "received_bytes": round(sum(iv.rate_bps for iv in intervals) / 8),
                        "intervals": seconds}
    if iperf:
        out["iperf3"] = iperf
    bases = [r for r in free if any(t.startswith("robots/") for _, t in outputs[r["id"]])]
    if bases:
        base = bases[0]
        sent = state_delivery(outputs, tuple(base["source"]))
        out["delivery"] = {"base": base["id"], "publishers": {
            space: {"sent": len(ms), "delivered": sum(m["delivered"] for m in ms),
                    "by_distance": delivery_by_distance(ms)}
            for space, ms in sent.items()}}
    return out
