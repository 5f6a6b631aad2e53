"""Which container image runs a RUNE module: a registry of module patterns.

In RUNE a SPACE names a shared object to load (``map_manager.so.1``, ``robot.so.1``). Here every
space is a container, so the module name is looked up in a registry of glob patterns, each bound
to an image and a *kind*. The kind tells the master how to treat the space: exactly one
``map_manager`` per experiment, one ``robot`` per robot of the scenario, and ``space`` for any
other program that only takes part in the step barrier and the conduits; ``free`` for a robot of
the scenario whose program is an unmodified image that keeps no barrier (a free-running space:
the scenario's ``free:`` says how it moves).

The registry is an instance, not a module-level table: a test or a user builds
their own from :func:`default_registry` and ``register()``s more patterns; a RUNE file can add its
own with a ``BGNMODULELIST`` section. When several patterns match, the one registered last wins,
so a user's pattern overrides the defaults. An unknown module is an error that lists the valid
patterns.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from fnmatch import fnmatchcase

#: How the master treats a space whose module has this kind.
KINDS: tuple[str, ...] = ("map_manager", "robot", "space", "free")
#: The kinds that are robots of the scenario: on the experiment network, shaped, in the world.
ROBOT_KINDS: tuple[str, ...] = ("robot", "free")

#: Image names (repository, without tag) that images/build.py produces for the two spaces.
MAP_MANAGER_IMAGE = "mapmanager"
ROBOT_IMAGE = "robot"

_PATTERN = re.compile(r"[A-Za-z0-9_.*?\[\]!-]+")
_IMAGE = re.compile(r"[a-z0-9][a-z0-9._/:@-]*")


class UnknownModuleError(LookupError):
    """No pattern of the registry matches a module name."""


@dataclass(frozen=True, slots=True)
class ModuleBinding:
    """Modules matching ``pattern`` run ``image`` and are treated as ``kind``."""

    pattern: str
    kind: str
    image: str

    def __post_init__(self) -> None:
        if not _PATTERN.fullmatch(self.pattern):
            raise ValueError(f"bad module pattern {self.pattern!r}")
        if self.kind not in KINDS:
            raise ValueError(f"unknown module kind {self.kind!r}; valid kinds: {', '.join(KINDS)}")
        if not _IMAGE.fullmatch(self.image):
            raise ValueError(f"bad image name {self.image!r} (lower case, e.g. my/robot:1.0)")

    def matches(self, module: str) -> bool:
        return fnmatchcase(module, self.pattern)


class ModuleRegistry:
    """Module patterns → (kind, image); later registrations take precedence."""

    def __init__(self, bindings: Iterable[ModuleBinding] = ()) -> None:
        self._bindings: list[ModuleBinding] = list(bindings)

    def register(self, pattern: str, kind: str, image: str) -> ModuleBinding:
        """Bind ``pattern`` to ``kind`` and ``image``; raises ValueError on a bad argument."""
        binding = ModuleBinding(pattern, kind, image)
        self._bindings.append(binding)
        return binding

    def resolve(self, module: str) -> ModuleBinding:
        """The binding for ``module``; raises :class:`UnknownModuleError` naming the valid ones."""
        for binding in reversed(self._bindings):
            if binding.matches(module):
                return binding
        valid = ", ".join(self.patterns()) or "(none registered)"
        raise UnknownModuleError(f"unknown module {module!r}; valid modules: {valid}")

    def patterns(self) -> tuple[str, ...]:
        """Every registered pattern, in registration order, without repeats."""
        return tuple(dict.fromkeys(b.pattern for b in self._bindings))

    def copy(self) -> ModuleRegistry:
        return ModuleRegistry(self._bindings)


def default_registry() -> ModuleRegistry:
    """A fresh registry holding the project's own modules (the thesis' names)."""
    return ModuleRegistry(
        [
            ModuleBinding("map_manager.so.*", "map_manager", MAP_MANAGER_IMAGE),
            ModuleBinding("robot.so.*", "robot", ROBOT_IMAGE),
        ]
    )
