"""The single tree of milestones in configuration-time space (x, y, t), grown from the source.

A milestone's weight is ``w(x) = neighbours(x) + 1``. Neighbours are counted the way EST
implementations do it (OMPL's EST, Hsu et al.'s grid): the milestones sharing x's cell in a grid
of side ``cell`` over ``(x, y, w·vmax·t)`` — time is scaled to metres by the robot's top speed
(times ``w = time_weight``: with w = 1 a second of waiting counts like the distance the robot
could have travelled; a smaller w makes cells longer in time, so the density, and with it the
choice of where to expand, is driven more by space than by time). This makes w O(1) and
picking "x with probability ∝ 1/w(x)" exact and cheap: the 1/w of a cell's milestones sum to one,
so it is a uniformly chosen occupied cell, then a uniformly chosen milestone in it. Sparse regions
are expanded first, which is what makes the planner "expansive".
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
Cell = tuple[int, int, int]


class Roadmap:
    """Growable arrays of milestones (position, arrival time, parent) and their grid cells."""

    def __init__(
        self,
        root: Array,
        t0: float,
        vmax: float,
        cell: float,
        goal: Array,
        time_weight: float = 1.0,
        to_goal: Callable[[Array], Array] | None = None,
    ) -> None:
        self._vmax = vmax
        self._goal = np.asarray(goal, dtype=float)
        self._to_goal = to_goal or (lambda pos: np.hypot(*(pos - self._goal).T))
        self._time_scale = vmax * time_weight
        self._cell = cell
        self._n = 0
        self._xy = np.empty((256, 2))
        self._t = np.empty(256)
        self._parent = np.empty(256, dtype=np.int64)
        self._estimate = np.empty(256)  # t + 2·(time to the goal: straight, or the guide's)
        self._members: dict[Cell, list[int]] = {}
        self._cells: list[Cell] = []
        self.add(np.asarray(root, dtype=float).reshape(1, 2), np.array([t0]), np.array([-1]))

    def __len__(self) -> int:
        return self._n

    @property
    def positions(self) -> Array:
        return self._xy[: self._n]

    @property
    def times(self) -> Array:
        return self._t[: self._n]

    def _keys(self, pos: Array, t: Array) -> list[Cell]:
        q = np.floor(np.column_stack([pos, self._time_scale * t]) / self._cell).astype(np.int64)
        return [tuple(k) for k in q.tolist()]

    def neighbours(self, pos: Array, t: Array) -> NDArray[np.int64]:
        """How many existing milestones share the cell of each ``(pos, t)``."""
        return np.array([len(self._members.get(k, ())) for k in self._keys(pos, t)], dtype=np.int64)

    def add(self, pos: Array, t: Array, parent: NDArray[np.int64]) -> NDArray[np.int64]:
        """Register milestones; returns their indices."""
        k = len(t)
        self._grow(self._n + k)
        idx = np.arange(self._n, self._n + k)
        self._xy[idx] = pos
        self._t[idx] = t
        self._parent[idx] = parent
        self._estimate[idx] = t + 2.0 * self._to_goal(pos) / self._vmax
        for i, key in zip(idx.tolist(), self._keys(pos, t), strict=True):
            members = self._members.get(key)
            if members is None:
                self._members[key] = members = []
                self._cells.append(key)
            members.append(i)
        self._n += k
        return idx

    def pick(self, rng: np.random.Generator) -> int:
        """A milestone drawn with probability proportional to 1/w(x)."""
        members = self._members[self._cells[int(rng.integers(len(self._cells)))]]
        return members[int(rng.integers(len(members)))]

    def pick_promising(self, rng: np.random.Generator, top: int = 8) -> int:
        """One of the ``top`` milestones with the best weighted arrival estimate, uniformly.

        The estimate is the milestone's time plus twice the time to the goal along the straight
        line, or along the guide's way round walls when there is one (weighted A*: with weight 1
        every milestone on the straight line at top speed ties with the source, and the frontier
        would not advance). Choosing among several keeps a stuck milestone from being picked for
        ever.
        """
        if self._n <= top:
            return int(rng.integers(self._n))
        best = np.argpartition(self._estimate[: self._n], top)[:top]
        return int(best[rng.integers(top)])

    def path_to(self, i: int) -> Array:
        """Waypoints ``[t, x, y]`` from the root to milestone ``i``."""
        chain = []
        while i >= 0:
            chain.append(i)
            i = int(self._parent[i])
        chain.reverse()
        return np.column_stack([self._t[chain], self._xy[chain]])

    def _grow(self, needed: int) -> None:
        size = len(self._t)
        if needed <= size:
            return
        new = max(needed, 2 * size)
        self._xy = np.resize(self._xy, (new, 2))
        self._t = np.resize(self._t, new)
        self._parent = np.resize(self._parent, new)
        self._estimate = np.resize(self._estimate, new)
