"""Which files on the master's host the control API may read: only below its input folders.

The master runs as root, so a path in a request (``"scenario": "/etc/shadow"``) must not become
a read on the caller's behalf. A request names its experiment by inline text, or by a path that
resolves (symlinks followed, ``..`` collapsed) to a file below one of the folders the master
was started with (``rune serve --inputs DIR``; ``rune run FOLDER`` reads its own folder). Any
other path is refused with the same answer whether it exists or not, and nothing of a refused
file is ever opened, let alone quoted.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path


class InputRefused(ValueError):
    """A request field names a path the master will not read; ``field`` is the body's field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass(frozen=True)
class InputFolders:
    """The folders (resolved) below which the API may read experiment files; none: inline text
    only, the default."""

    roots: tuple[Path, ...] = ()

    @classmethod
    def of(cls, folders: Iterable[str | Path]) -> InputFolders:
        return cls(tuple(Path(f).resolve() for f in folders))

    def describe(self) -> str:
        return ", ".join(str(r) for r in self.roots) or "none"

    def resolve(self, text: str, field: str) -> Path:
        """The file ``text`` names, resolved, if it lies below a root; else InputRefused."""
        inline = f"send the file's text as {field}_text instead"
        if not self.roots:
            raise InputRefused(field, f"this master reads no files on its host; {inline}")
        if "\0" in text:
            raise InputRefused(field, "the path contains a NUL byte")
        try:
            path = Path(text).resolve()
        except (OSError, RuntimeError, ValueError):  # a symlink loop, an unusable path
            path = None
        if path is None or not any(path.is_relative_to(root) for root in self.roots):
            shown = text if len(text) <= 200 else text[:200] + "…"
            raise InputRefused(field, f"{shown!r} is not below the folders this master reads "
                                      f"experiments from ({self.describe()}); {inline}")
        return path


#: Inline text only: what a master reads when it is given no folder.
NO_INPUTS = InputFolders()
