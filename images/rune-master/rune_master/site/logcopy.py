"""The spaces' logs copied out of their containers at the end of a run.

Each space's ``/var/log/rune`` comes out of its container as a tar (the engine's archive API,
running or exited), and what it holds lands in ``<logs>/<space>/``. The copies start as the
spaces stop: the spaces stop one at a time (``.node.stop_one_at_a_time``), so the copy of
one overlaps the stop of the next, and a few copies are in flight at once (the engine spends
most of one on its own mount and tar). A space's copy is made once, whoever asks first; what
``then`` does with a space once its copy is done (remove its container) runs in the same worker.
"""

from __future__ import annotations

import io
import tarfile
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path

Progress = Callable[[str, int, int], None]
#: Copies in flight at once.
LOG_COPY_CONCURRENCY = 4


class LogCopy:
    """Copy spaces' logs into ``folder``; ``archive_of(space)`` gives a space's tar (or None),
    ``then(space)`` is called after a copy that went well. A space whose archive is missing or
    holds no file is in :attr:`missing`, with why (``known`` may say it, e.g. its node lost):
    a run's results say which logs they lack, never read an absent log as an empty one."""

    def __init__(self, folder: Path, archive_of: Callable[[str], bytes | None],
                 then: Callable[[str], None] = lambda space: None,
                 known: dict[str, str] | None = None) -> None:
        self.folder = folder
        self.archive_of = archive_of
        self.then = then
        self.known = dict(known or {})
        self.missing: dict[str, str] = {}
        self._pool = ThreadPoolExecutor(LOG_COPY_CONCURRENCY, thread_name_prefix="logs")
        self._copies: dict[str, Future[None]] = {}

    def copy(self, space: str) -> None:
        """Start copying ``space``'s logs (once: a second call does nothing)."""
        if space not in self._copies:
            self._copies[space] = self._pool.submit(self._copy, space)

    def finish(self, spaces: Iterable[str], progress: Progress = lambda w, d, t: None) -> None:
        """Copy the logs of every one of ``spaces`` not yet started, and wait for all; the first
        copy that failed is raised once every other is done."""
        for space in spaces:
            self.copy(space)
        pending = set(self._copies.values())
        total = len(pending)
        try:
            while pending:
                _, pending = wait(pending, return_when=FIRST_COMPLETED)
                progress("logs", total - len(pending), total)
        finally:
            self._pool.shutdown()
        for future in self._copies.values():
            future.result()

    def _copy(self, space: str) -> None:
        data = self.archive_of(space)
        if not data:
            self.missing[space] = self.known.get(space, "no log archive: its container is gone")
            return
        with tarfile.open(fileobj=io.BytesIO(data)) as tar:  # it holds "rune/…": keep what is in
            members = log_files(tar)
            tar.extractall(self.folder / space, members=members)
        if not any(m.isfile() for m in members):
            self.missing[space] = "its log folder held no file"
        self.then(space)


def log_files(tar: tarfile.TarFile) -> list[tarfile.TarInfo]:
    """The plain files and folders under the archive's top folder, renamed to lie below it.

    A space's archive is untrusted: nothing but regular files and directories, and no name
    that climbs out (what ``filter="data"`` does, which the images' Python 3.11.2 lacks).
    """
    out = []
    for m in tar.getmembers():
        name = m.name.split("/", 1)[1] if "/" in m.name else ""
        if not name or name.startswith("/") or ".." in name.split("/"):
            continue
        if m.isfile() or m.isdir():
            m.name, m.mode = name, m.mode & 0o755
            out.append(m)
    return out
