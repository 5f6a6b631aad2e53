"""JSON-lines logs of a space: one object per line in ``/var/log/rune/<space>.jsonl``.

The master copies the whole directory out of every container when a run ends, so a space only
has to append. Lines are buffered and flushed by the space every step or every few steps (a
hundred robots writing lines every step must not cost a system call per line), and on close.
Numpy scalars and arrays are written as plain numbers and lists, so callers may pass what they
compute with.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

#: Where a space writes its logs in its container (the master copies the folder out).
SPACE_LOG_DIR = "/var/log/rune"
LOG_DIR = Path(os.environ.get("RUNE_LOG_DIR", SPACE_LOG_DIR))


def _plain(value: Any) -> Any:
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


class JsonlLog:
    """Append events to one JSON-lines file; every line has ``event`` and wall ``time``."""

    def __init__(self, path: Path, clock: Callable[[], float] = time.time) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._clock = clock
        self._file: IO[str] = path.open("a", encoding="utf-8", buffering=1 << 16)

    @classmethod
    def for_space(cls, space: str, directory: Path = LOG_DIR) -> JsonlLog:
        return cls(directory / f"{space}.jsonl")

    def write(self, event: str, **fields: Any) -> None:
        line = json.dumps({"event": event, "time": round(self._clock(), 6), **fields},
                          default=_plain, separators=(",", ":"))
        self._file.write(line + "\n")

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> JsonlLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_jsonl(path: Path) -> list[dict]:
    """Every object of a JSON-lines log (for tests and results); a torn last line is skipped."""
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out
