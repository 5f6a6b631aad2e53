"""How a free-running space moves: waypoints with speeds, or a mobility trace, as ``[t, x, y]``.

A free-running robot (``free:`` in the scenario, module kind ``free``) does not plan: the Map
Manager moves it along a trajectory fixed before the run, made here from one of

* ``waypoints``: ``[x, y]`` or ``[x, y, speed]`` in order from the first, each reached at the
  speed given with it (else ``speed``), setting off at ``start_s``;
* a trace in one of two formats that mobility generators write:

  - ns-2 movement files (``setdest``'s output, BonnMotion's ``NSFile``): ``$node_(i) set X_
    x`` / ``Y_`` / ``Z_`` for the start, then ``$ns_ at t "$node_(i) setdest x y speed"``: at
    ``t`` the node heads for ``(x, y)`` at ``speed`` from wherever it is, which a later
    ``setdest`` may interrupt (``$god_`` lines are ns-2's bookkeeping and skipped);
  - BonnMotion's own ``.movements`` (optionally gzipped): one line per node, ``t x y t x y …``.

A trace is read from a file below the scenario file's own folder (never anywhere else: a
scenario may come from a user of the API), or given inline as ``text``. A bad line is
``FILE:LINE: message``.
"""

from __future__ import annotations

import gzip
import math
import os
import re
from collections.abc import Sequence
from itertools import pairwise
from pathlib import Path

from rune_master.definitions.errors import DefinitionError
from rune_master.definitions.files import MAX_INPUT_BYTES, read_input
from runespace.motion import through_waypoints

Waypoint = tuple[float, float, float]  # t, x, y
FORMATS = ("ns2", "bonnmotion")
__all__ = ["FORMATS", "TraceError", "parse_bonnmotion", "parse_ns2", "read_trace", "shifted",
           "through_waypoints", "top_speed"]

#: Decompressed, a trace may be this large (BonnMotion's files compress about tenfold).
MAX_TRACE_BYTES = 16 * MAX_INPUT_BYTES
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_SET = re.compile(rf"\$node_\((\d+)\)\s+set\s+([XYZ])_\s+({_NUM})\s*$")
_SETDEST = re.compile(
    rf"\$ns_\s+at\s+({_NUM})\s+\"\s*\$node_\((\d+)\)\s+setdest\s+({_NUM})\s+({_NUM})\s+({_NUM})"
    r"\s*\"\s*$")
_GOD = re.compile(r"(\$ns_\s+at\s+\S+\s+\")?\s*\$god_\s")


class TraceError(DefinitionError):
    pass


def read_trace(file: str | None, text: str | None, fmt: str, node: int, base: str | None,
               ) -> list[Waypoint]:
    """The trajectory of ``node`` in a trace: the file (relative to ``base``, the scenario
    file's folder; None: the scenario has no folder, so only ``text`` may be given) or the
    inline ``text``. Raises :class:`TraceError` as ``FILE:LINE: message``."""
    if text is not None:
        name, body = "<trace text>", text
    else:
        assert file is not None
        name, body = _read_below(file, base)
    nodes = parse_ns2(body, name) if fmt == "ns2" else parse_bonnmotion(body, name)
    if node not in nodes:
        have = ", ".join(str(n) for n in sorted(nodes)) or "none"
        raise TraceError.at(name, 1, 1, f"no node {node} in this {fmt} trace (nodes: {have})")
    return nodes[node]


def _read_below(file: str, base: str | None) -> tuple[str, str]:
    if base is None:
        raise TraceError.at(file, 1, 1, "a trace file is read only beside a scenario file on "
                                        "the master's disk; give the trace inline (text:)")
    root = os.path.realpath(base)
    path = os.path.realpath(os.path.join(root, file))
    if os.path.commonpath([root, path]) != root:
        raise TraceError.at(file, 1, 1, "a trace file must be in the scenario file's folder "
                                        f"or below it ({base})")
    shown = os.path.relpath(path) if not os.path.isabs(file) else path
    if path.endswith(".gz"):
        raw = Path(path)
        if not raw.is_file():
            raise TraceError.at(shown, 1, 1, "cannot read trace file: not a regular file")
        try:
            with gzip.open(raw, "rb") as fh:
                data = fh.read(MAX_TRACE_BYTES + 1)
        except (OSError, EOFError) as exc:
            raise TraceError.at(shown, 1, 1, f"cannot read trace file: {exc}") from None
        if len(data) > MAX_TRACE_BYTES:
            raise TraceError.at(shown, 1, 1, f"trace is over {MAX_TRACE_BYTES:,} bytes")
        try:
            return shown, data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise TraceError.at(shown, 1, 1, f"not UTF-8 text (byte {exc.start})") from None
    return shown, read_input(path, "trace file")


def parse_ns2(text: str, file: str = "<trace>") -> dict[int, list[Waypoint]]:
    """Every node's trajectory in an ns-2 movement file."""
    start: dict[int, list[float | None]] = {}
    moves: list[tuple[float, int, float, float, float, int]] = []
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line or _GOD.match(line):
            continue
        if m := _SET.match(line):
            node, axis, value = int(m[1]), m[2], float(m[3])
            xy = start.setdefault(node, [None, None])
            if axis != "Z":
                xy["XY".index(axis)] = value
            continue
        if m := _SETDEST.match(line):
            t, node, x, y, v = float(m[1]), int(m[2]), float(m[3]), float(m[4]), float(m[5])
            if t < 0 or v < 0:
                raise TraceError.at(file, n, 1, "setdest needs a time and a speed of at least 0")
            moves.append((t, node, x, y, v, n))
            continue
        raise TraceError.at(file, n, 1, f"not an ns-2 movement line: {raw.strip()[:80]!r}; "
                                        'expected $node_(i) set X_ x, or $ns_ at t '
                                        '"$node_(i) setdest x y speed"')
    out: dict[int, list[Waypoint]] = {}
    for node, (x, y) in start.items():
        if x is None or y is None:
            raise TraceError.at(file, 1, 1, f"node {node} has no starting "
                                            f"{'X_' if x is None else 'Y_'}")
        out[node] = [(0.0, x, y)]
    for t, node, x, y, v, n in sorted(moves, key=lambda m: (m[0], m[5])):
        if node not in out:
            raise TraceError.at(file, n, 1, f"node {node} moves before it has a start "
                                            "($node_(i) set X_ / Y_)")
        _head_for(out[node], t, (x, y), v)
    return out


def _head_for(w: list[Waypoint], t: float, to: tuple[float, float], v: float) -> None:
    """From time ``t`` on, go from where the trajectory ``w`` is at ``t`` towards ``to`` at
    ``v`` (what a later setdest interrupts of the last one is cut off)."""
    here = _at(w, t)
    while w and w[-1][0] > t:
        w.pop()
    if not w or w[-1][1:] != here or w[-1][0] < t:
        w.append((t, *here))
    d = math.dist(here, to)
    if v > 0 and d > 0:
        w.append((t + d / v, *to))


def _at(w: list[Waypoint], t: float) -> tuple[float, float]:
    if t <= w[0][0]:
        return w[0][1], w[0][2]
    for (t0, x0, y0), (t1, x1, y1) in pairwise(w):
        if t0 <= t <= t1:
            f = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
            return x0 + (x1 - x0) * f, y0 + (y1 - y0) * f
    return w[-1][1], w[-1][2]


def parse_bonnmotion(text: str, file: str = "<trace>") -> dict[int, list[Waypoint]]:
    """Every node's trajectory in a BonnMotion ``.movements`` file (2-D: ``t x y`` triples)."""
    out: dict[int, list[Waypoint]] = {}
    node = 0
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            bad = next(v for v in line.split() if not re.fullmatch(_NUM, v))
            raise TraceError.at(file, n, 1, f"not a number: {bad[:40]!r}; a BonnMotion "
                                            "line is t x y t x y …") from None
        if len(values) % 3:
            raise TraceError.at(file, n, 1, f"{len(values)} numbers: a 2-D BonnMotion line "
                                            "holds t x y triples (3-D traces are not read)")
        w = [(values[i], values[i + 1], values[i + 2]) for i in range(0, len(values), 3)]
        for i, (a, b) in enumerate(pairwise(w)):
            if b[0] < a[0]:
                raise TraceError.at(file, n, 1, f"time goes back at triple {i + 2} ({b[0]} after "
                                                f"{a[0]})")
        if not all(math.isfinite(v) for v in values):
            raise TraceError.at(file, n, 1, "numbers must be finite")
        if w[0][0] > 0:  # it stands where it first is until then
            w.insert(0, (0.0, w[0][1], w[0][2]))
        out[node] = w
        node += 1
    return out


def shifted(w: list[Waypoint], offset: tuple[float, float]) -> list[Waypoint]:
    dx, dy = offset
    return [(t, x + dx, y + dy) for t, x, y in w]


def top_speed(w: Sequence[Waypoint]) -> float:
    """The fastest leg of a trajectory, m/s (0 for one that stands)."""
    best = 0.0
    for (t0, x0, y0), (t1, x1, y1) in pairwise(w):
        d = math.hypot(x1 - x0, y1 - y0)
        if d > 0:
            best = max(best, math.inf if t1 <= t0 else d / (t1 - t0))
    return best
