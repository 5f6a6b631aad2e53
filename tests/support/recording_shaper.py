"""A shaper that touches nothing and records what it would apply: for the master's tests.

It runs the same pure path as the real backends (layout, quantisation, diff), so a test of
the master can check which pairs changed per step without root. Test support, not product.
"""

from __future__ import annotations

from collections.abc import Mapping

from channel.deltaq import DeltaQ, DeltaQMatrix
from channel.netns import Netns
from channel.shaper.base import ShaperError, quantise_step
from channel.shaper.batch import from_row
from channel.shaper.spec import CUT, Peer, QuantisedDeltaQ, changed, layout_peers, shaping_spec


class RecordingShaper:
    name = "record"

    def __init__(self) -> None:
        self.layouts: dict[str, dict[str, Peer]] = {}
        self.where: dict[str, tuple[str, str]] = {}
        self.applied: dict[str, dict[str, QuantisedDeltaQ]] = {}
        self.log: list[tuple[str, dict[str, QuantisedDeltaQ]]] = []
        self.closed_with_namespaces_going: bool | None = None  # None: not closed yet

    def attach(self, node_id: str, netns: Netns, ifname: str, peers: Mapping[str, str]) -> None:
        if node_id in self.layouts:
            raise ShaperError(f"node {node_id} is already attached")
        try:
            self.layouts[node_id] = layout_peers(peers)
        except ValueError as err:
            raise ShaperError(f"node {node_id}: {err}") from err
        self.where[node_id] = (netns.path, ifname)
        self.applied[node_id] = dict.fromkeys(peers, CUT)

    def apply(self, node_id: str, row: Mapping[str, DeltaQ]) -> int:
        if node_id not in self.layouts:
            raise ShaperError(f"node {node_id} is not attached")
        try:
            delta = changed(self.applied[node_id], shaping_spec(row, self.layouts[node_id]))
        except (KeyError, ValueError) as err:
            raise ShaperError(f"node {node_id}: {err}") from err
        self.applied[node_id].update(delta)
        if delta:
            self.log.append((node_id, delta))
        return len(delta)

    def apply_matrix(self, matrix: DeltaQMatrix) -> int:
        """Same contract as ``KernelShaper.apply_matrix`` (same quantisation, same diff)."""
        nodes = matrix.nodes
        q_all = quantise_step(matrix)
        position = {n: j for j, n in enumerate(nodes)}
        total = 0
        for i, node in enumerate(nodes):
            if node not in self.layouts:
                continue
            missing = [p for p in self.layouts[node] if p not in position]
            if missing:
                raise ShaperError(f"node {node}: peers missing from the matrix: {missing[:5]}")
            wanted = {p: from_row(q_all[i, position[p]]) for p in self.layouts[node]}
            delta = changed(self.applied[node], wanted)
            self.applied[node].update(delta)
            if delta:
                self.log.append((node, delta))
            total += len(delta)
        return total

    def flush(self, timeout_s: float = 1.0) -> None:
        pass

    def detach(self, node_id: str) -> None:
        if self.layouts.pop(node_id, None) is None:
            raise ShaperError(f"node {node_id} is not attached")
        self.applied.pop(node_id)
        self.where.pop(node_id)

    def close(self, namespaces_going: bool = False) -> None:
        self.closed_with_namespaces_going = namespaces_going
        for node_id in list(self.layouts):
            self.detach(node_id)
