"""The wire between the master and a node's agent (``rune agent``), defined once for both sides.

One WebSocket per agent for the whole experiment (the master's agents endpoint, ``/v1/agents``,
with the experiment's agent token). Control messages are JSON text frames with a ``type``;
bulk ones (a step's ΔQ changes, a space's logs, an image) are binary frames: a 4-byte length,
a JSON header with a ``type``, then the payload.

    agent  → master   hello {node, mtu, backend, images}       who it is, what its node has
    master → agent    welcome {address, port, images}          listen for the spaces there
    agent  → master   listening {need}                         images the node lacks
    master → agent    image (binary: header {tag, last})       a chunk of ``docker save``
    agent  → master   image_loaded {tag}
    master → agent    prepare {spaces, robots, backend}        CONDUIT tables, shaper attach
    agent  → master   prepared {backend, ms} | error {why}
    agent  → master   arrived {step, spaces, reports}          its node's spaces at barrier k
    agent  → master   gone {space, why}                        a space's connection closed
    master → agent    shape (binary: header {step, count})     this step's changed pairs
    agent  → master   shaped {step, changed, ms}               applied, and how long it took
    master → agent    release {step, everyone, special}        the frames for its spaces
    master → agent    control {op, space}                      a fault: kill, pause, unpause
    agent  → master   controlled {op, space}
    master → agent    collect_logs {}                          after the stop
    agent  → master   logs (binary: header {space}) … logs_done {}
    master → agent    close {}                                 undo the shaper's state
    agent  → master   closed {problems}
    master → agent    leave {}                                 remove the run's containers here
    agent  → master   leaving {}                               (then the agent's own goes)

Per step, so, one message each way per node for the barrier and one each way for the shaper,
whatever the number of robots on the node: the master's work grows with the nodes.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import numpy as np

from channel.deltaq import DeltaQMatrix

AGENTS_PATH = "/v1/agents"
#: The largest message either side accepts (a node's logs or an image chunk).
MAX_MESSAGE = 64 << 20
#: ``docker save`` is streamed in chunks of this size.
IMAGE_CHUNK = 4 << 20

_LENGTH = struct.Struct("!I")
#: One changed pair: sender, receiver (indices into the experiment's robots), ΔQ, linked.
CHANGE = np.dtype([("i", ">i4"), ("j", ">i4"), ("loss", ">f8"), ("delay_ms", ">f8"),
                   ("jitter_ms", ">f8"), ("bandwidth_bps", ">f8"), ("linked", "u1")])


def text(kind: str, **fields: object) -> str:
    return json.dumps({"type": kind, **fields})


def binary(kind: str, payload: bytes, **fields: object) -> bytes:
    header = json.dumps({"type": kind, **fields}).encode()
    return _LENGTH.pack(len(header)) + header + payload


def decode(message: str | bytes) -> tuple[dict, bytes]:
    """A message's header (with its ``type``) and its payload (empty for text messages)."""
    if isinstance(message, str):
        return json.loads(message), b""
    (length,) = _LENGTH.unpack_from(message)
    return json.loads(message[4:4 + length]), message[4 + length:]


def pack_changes(matrix: DeltaQMatrix, i: np.ndarray, j: np.ndarray) -> bytes:
    """The pairs (i, j) of a step's matrix, as the agent's payload."""
    out = np.empty(len(i), dtype=CHANGE)
    out["i"], out["j"] = i, j
    for name in ("loss", "delay_ms", "jitter_ms", "bandwidth_bps"):
        out[name] = getattr(matrix, name)[i, j]
    out["linked"] = matrix.linked[i, j]
    return out.tobytes()


@dataclass
class NodeMatrix:
    """The agent's copy of the step's ΔQ: every pair starts with no link; changes land here."""

    nodes: tuple[str, ...]

    def __post_init__(self) -> None:
        n = len(self.nodes)
        self.loss = np.ones((n, n))
        self.delay_ms = np.zeros((n, n))
        self.jitter_ms = np.zeros((n, n))
        self.bandwidth_bps = np.zeros((n, n))
        self.linked = np.zeros((n, n), dtype=bool)

    def update(self, payload: bytes) -> DeltaQMatrix:
        changes = np.frombuffer(payload, dtype=CHANGE)
        i, j = changes["i"].astype(np.int64), changes["j"].astype(np.int64)
        for name in ("loss", "delay_ms", "jitter_ms", "bandwidth_bps"):
            getattr(self, name)[i, j] = changes[name]
        self.linked[i, j] = changes["linked"].astype(bool)
        return DeltaQMatrix(self.nodes, self.loss, self.delay_ms, self.jitter_ms,
                            self.bandwidth_bps, self.linked)
