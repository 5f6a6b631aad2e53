"""The parsed experiment: frozen SPACEs and the directed CONDUITs between them.

This is plain data: the testbed builds containers and networks from it, tests
build it by hand. Conduits are stored expanded — every pattern and range of the file already
replaced by the ordered pairs it stands for — so a consumer never needs to know the compact
syntax. A conduit is directed, as in RUNE: ``(a, b)`` lets ``a`` send to ``b``.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence, Set
from dataclasses import dataclass, field

import numpy as np

from rune_master.definitions.errors import Position
from rune_master.definitions.modules import ROBOT_KINDS


@dataclass(frozen=True, slots=True)
class Space:
    """One space: ``name`` runs ``module`` (an ``image`` of the given ``kind``) on ``host``.

    ``host`` is ``local`` (the master's node), ``any`` (the master spreads such spaces over the
    ready nodes), or a node's host name or address (:mod:`rune_master.site.placement`). ``where``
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


class Conduits(Set[tuple[str, str]]):
    """The directed conduits as a set of ``(from, to)`` pairs, held as a boolean matrix over
    the spaces in file order: ``CONDUIT(*, *)`` over a thousand spaces is a million pairs, which
    as Python tuples took seconds to build; as a matrix, milliseconds."""

    __slots__ = ("_count", "_index", "_matrix", "_names")

    def __init__(self, names: Sequence[str], matrix: np.ndarray) -> None:
        if matrix.shape != (len(names), len(names)) or matrix.diagonal().any():
            raise ValueError("conduits: an n×n matrix over the spaces, no space to itself")
        self._names = tuple(names)
        self._index = {n: i for i, n in enumerate(self._names)}
        self._matrix = matrix.astype(bool, copy=True)
        self._matrix.setflags(write=False)
        self._count = int(self._matrix.sum())

    @classmethod
    def of_pairs(cls, names: Sequence[str], pairs: Iterable[tuple[str, str]]) -> Conduits:
        index = {n: i for i, n in enumerate(names)}
        matrix = np.zeros((len(names), len(names)), dtype=bool)
        for a, b in pairs:
            if a not in index or b not in index:
                raise ValueError(f"conduit ({a}, {b}) names an unknown space")
            if a == b:
                raise ValueError(f"conduit ({a}, {b}) connects a space to itself")
            matrix[index[a], index[b]] = True
        return cls(names, matrix)

    def __contains__(self, pair: object) -> bool:
        if not (isinstance(pair, tuple) and len(pair) == 2):
            return False
        i, j = self._index.get(pair[0]), self._index.get(pair[1])
        return i is not None and j is not None and bool(self._matrix[i, j])

    def __iter__(self) -> Iterator[tuple[str, str]]:
        names = self._names
        for i, j in zip(*np.nonzero(self._matrix), strict=True):
            yield names[i], names[j]

    def __len__(self) -> int:
        return self._count

    def __hash__(self) -> int:
        return self._hash()

    def __repr__(self) -> str:
        return f"Conduits({self._count} pairs over {len(self._names)} spaces)"

    def to(self, a: str) -> tuple[str, ...]:
        """The spaces ``a`` may send to, in file order."""
        i = self._index.get(a)
        if i is None:
            return ()
        return tuple(self._names[j] for j in np.flatnonzero(self._matrix[i]))


@dataclass(frozen=True)
class ExperimentDefinition:
    """Spaces in file order, and the expanded directed conduits between them (any iterable of
    pairs is taken, and held as :class:`Conduits`)."""

    spaces: tuple[Space, ...]
    conduits: Conduits
    file: str = field(default="<string>", compare=False)
    _index: dict[str, Space] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        index = {s.name: s for s in self.spaces}
        if len(index) != len(self.spaces):
            raise ValueError("space names must be unique")
        if not isinstance(self.conduits, Conduits) or self.conduits._names != tuple(index):
            object.__setattr__(self, "conduits", Conduits.of_pairs(tuple(index), self.conduits))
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
        return self.conduits.to(a)

    def of_kind(self, kind: str) -> tuple[Space, ...]:
        return tuple(s for s in self.spaces if s.kind == kind)

    @property
    def robots(self) -> tuple[Space, ...]:
        """The robots of the scenario: stepped ones and free-running ones."""
        return tuple(s for s in self.spaces if s.kind in ROBOT_KINDS)

    @property
    def free_running(self) -> tuple[Space, ...]:
        return self.of_kind("free")

    @property
    def in_barrier(self) -> tuple[str, ...]:
        """The spaces the step barrier waits for: all but the free-running ones."""
        return tuple(s.name for s in self.spaces if s.kind != "free")

    @property
    def map_managers(self) -> tuple[Space, ...]:
        return self.of_kind("map_manager")
