"""Which node each space runs on: the SPACE host field, against the nodes the engine has.

Appendix C's second argument names where a space runs. Here it is one of:

* ``local``: the master's node (the engine ``DOCKER_HOST`` or the Docker context points at);
* ``any``: the master chooses: each such space goes, in the file's order, to the ready node
  that holds the fewest spaces so far (ties: by host name), so the spread is even and the same
  for the same file and nodes;
* a node's host name, or its address.

On a single engine there is one node, the engine itself. In a Docker Swarm every node that is
``ready`` and ``active`` can take spaces. A host that names no such node is an error at the
SPACE's host, naming the nodes there are; nothing is started. Pure: the caller lists the nodes.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from rune_master.definitions import DefinitionError, ExperimentDefinition, Position, Problem

LOCAL = "local"
ANY = "any"


@dataclass(frozen=True)
class Node:
    """One node of the engine: a swarm node, or the single engine itself."""

    hostname: str
    addr: str = ""
    ready: bool = True
    why_not: str = ""  # why it cannot take spaces ("down", "drain", …), when it cannot

    def describe(self) -> str:
        state = "ready" if self.ready else self.why_not or "not ready"
        where = f" ({self.addr})" if self.addr else ""
        return f"{self.hostname}{where}: {state}"


@dataclass(frozen=True)
class Placement:
    """Each space's node, and the nodes that take part (in host-name order)."""

    of: dict[str, str]  # space → node host name
    local: str

    @property
    def nodes(self) -> list[str]:
        return sorted(set(self.of.values()))

    @property
    def spans_nodes(self) -> bool:
        """True when some space runs away from the master's node."""
        return any(node != self.local for node in self.of.values())

    def spaces_on(self, node: str) -> list[str]:
        return [s for s, n in self.of.items() if n == node]


def place(definition: ExperimentDefinition, nodes: Sequence[Node], local: str) -> Placement:
    """Each space's node, or a DefinitionError with one problem per SPACE that cannot run."""
    ready = sorted((n for n in nodes if n.ready), key=lambda n: n.hostname)
    by_name = {n.hostname: n for n in nodes} | {n.addr: n for n in nodes if n.addr}
    of: dict[str, str] = {}
    problems: list[Problem] = []
    for space in definition.spaces:
        if space.host == ANY:
            continue
        host = local if space.host == LOCAL else space.host
        node = by_name.get(host)
        if node is None or not node.ready:
            problems.append(Problem(_where(space.host_where or space.where),
                                    _unusable(space.name, space.host, node, nodes)))
            continue
        of[space.name] = node.hostname
    if not ready and any(s.host == ANY for s in definition.spaces):
        first = next(s for s in definition.spaces if s.host == ANY)
        problems.append(Problem(_where(first.host_where or first.where),
                                f"no ready node to place {first.name} on; nodes: "
                                f"{_listing(nodes)}"))
    if problems:
        raise DefinitionError(problems)
    load = {n.hostname: sum(1 for v in of.values() if v == n.hostname) for n in ready}
    for space in definition.spaces:
        if space.host == ANY:
            node = min(ready, key=lambda n: (load[n.hostname], n.hostname))
            of[space.name] = node.hostname
            load[node.hostname] += 1
    return Placement({s.name: of[s.name] for s in definition.spaces}, local)


def _unusable(space: str, host: str, node: Node | None, nodes: Iterable[Node]) -> str:
    if node is None:
        return (f"SPACE {space}: no node {host!r} on this engine; nodes: {_listing(nodes)} "
                f"(or '{LOCAL}', or '{ANY}')")
    return f"SPACE {space}: node {host!r} cannot take spaces ({node.describe()})"


def _listing(nodes: Iterable[Node]) -> str:
    return ", ".join(n.describe() for n in sorted(nodes, key=lambda n: n.hostname)) or "none"


def _where(pos: Position | None) -> Position:
    return pos if pos is not None else Position("<definition>", 1, 1)
