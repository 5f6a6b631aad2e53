"""The parsed experiment: frozen SPACEs and the directed CONDUITs between them.

This is plain data: the testbed builds containers and networks from it, tests
build it by hand. Conduits are stored expanded — every pattern and range of the file already
replaced by the ordered pairs it stands for — so a consumer never needs to know the compact
syntax. A conduit is directed, as in RUNE: ``(a, b)`` lets ``a`` send to ``b``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from rune_master.definitions.errors import Position


@dataclass(frozen=True, slots=True)
class Space:
    """One space: ``name`` runs ``module`` (an ``image`` of the given ``kind``) on ``host``.

    ``host`` is ``local`` (the master's node), ``any`` (the master spreads such spaces over the
    ready nodes), or a node's host name or address (:mod:`rune_master.placement`). ``where``
    and ``host_where`` are the positions of the name and the host in the file, for later
    error messages.
    """

    name: str
    host: str
    module: str
    kind: str
    image: str
    where: Position | None = field(default=None, compare=False, repr=False)
    host_where: Position | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class ExperimentDefinition:
    """Spaces in file order, and the expanded directed conduits between them."""

    spaces: tuple[Space, ...]
    conduits: frozenset[tuple[str, str]]
    file: str = field(default="<string>", compare=False)
    _index: dict[str, Space] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        index = {s.name: s for s in self.spaces}
        if len(index) != len(self.spaces):
            raise ValueError("space names must be unique")
        for a, b in self.conduits:
            if a not in index or b not in index:
                raise ValueError(f"conduit ({a}, {b}) names an unknown space")
            if a == b:
                raise ValueError(f"conduit ({a}, {b}) connects a space to itself")
        object.__setattr__(self, "_index", index)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.spaces)

    def space(self, name: str) -> Space:
        """The space called ``name``; raises KeyError."""
        return self._index[name]

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def connected(self, a: str, b: str) -> bool:
        """True when a conduit lets ``a`` send to ``b``."""
        return (a, b) in self.conduits

    def linked(self, a: str, b: str) -> bool:
        """True when conduits connect ``a`` and ``b`` both ways."""
        return (a, b) in self.conduits and (b, a) in self.conduits

    def peers(self, a: str) -> tuple[str, ...]:
        """The spaces ``a`` may send to, in file order."""
        return tuple(s.name for s in self.spaces if (a, s.name) in self.conduits)

    def of_kind(self, kind: str) -> tuple[Space, ...]:
        return tuple(s for s in self.spaces if s.kind == kind)

    @property
    def robots(self) -> tuple[Space, ...]:
        return self.of_kind("robot")

    @property
    def map_managers(self) -> tuple[Space, ...]:
        return self.of_kind("map_manager")
