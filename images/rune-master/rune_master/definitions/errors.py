"""Problems found in a definition or scenario file, each pinned to a file, line and column.

Every check in :mod:`rune_master.definitions` reports through :class:`Problem`, so the CLI prints
one line per problem in the compiler's format (``FILE:LINE:COL: message``) that editors and CI
logs already know how to jump to. A check collects as many problems as it can before raising one
:class:`DefinitionError` that carries all of them.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from runespace.scenario import Position  # the scenario's objects carry where they were read

__all__ = ["DefinitionError", "Position", "Problem"]


@dataclass(frozen=True, slots=True)
class Problem:
    """One thing wrong with an input file, and where."""

    where: Position
    message: str

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"


#: Most problems one error lists: past it, one line says how many more there were (a file of
#: a thousand bad lines is not helped by a million messages).
MAX_PROBLEMS = 100


class DefinitionError(ValueError):
    """An input file is invalid; ``problems`` lists the problems found (at least one, at most
    :data:`MAX_PROBLEMS` and a last one that counts the rest)."""

    def __init__(self, problems: Iterable[Problem]) -> None:
        found = tuple(problems)
        if not found:
            raise ValueError("DefinitionError needs at least one problem")
        if len(found) > MAX_PROBLEMS + 1:
            rest = len(found) - MAX_PROBLEMS
            found = (*found[:MAX_PROBLEMS],
                     Problem(found[MAX_PROBLEMS].where, f"… and {rest:,} more problems"))
        self.problems: tuple[Problem, ...] = found
        super().__init__("\n".join(str(p) for p in self.problems))

    @classmethod
    def at(cls, file: str, line: int, col: int, message: str) -> DefinitionError:
        """The error for a single problem."""
        return cls([Problem(Position(file, line, col), message)])
