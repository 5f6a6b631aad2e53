"""A results folder as ``rune view`` reads it: nothing outside it, every line it uses checked.

``rune view DIR`` is pointed at folders it did not write, so everything it opens goes through
:class:`Folder`:

* a path is the folder (resolved once: the user named it) joined with plain names, each checked
  (:data:`~rune_master.definitions.rune.NAME` for what ``run.json`` or ``scenario.json`` name;
  never ``/``, ``.`` or ``..``); no entry below the folder may be a symbolic link, and what is
  opened must be a regular file (a FIFO would block the server, a directory is no log). It is
  opened with ``O_NOFOLLOW`` and checked again once open, so a link swapped in meanwhile is
  refused too;
* ``run.json`` and ``scenario.json`` (at most :data:`MAX_JSON_BYTES`) are validated whole by
  their models (:mod:`.records`);
* a JSON-lines log is a :class:`JsonLines`: read from a byte offset a line at a time (at most
  :data:`MAX_LINE_BYTES` a line), each line the replay uses validated by its model. A last line
  without its newline that does not parse is a write the run did not finish, and is skipped (as
  every reader of these logs does); any other line that is not a JSON object is an error.

Every problem is a :class:`FolderError` naming the file (under the folder as the user wrote it)
and, in a log, the line.
"""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TypeVar

from pydantic import TypeAdapter, ValidationError

from rune_master.results.files import ResultsError

#: run.json and scenario.json are small (scenario.json at 1,024 robots: about 300 kB).
MAX_JSON_BYTES = 16 << 20
#: A log line longer than this is not one a space wrote (a robot's step line: 300 bytes).
MAX_LINE_BYTES = 1 << 20
#: How much of a log is read at a time.
CHUNK_BYTES = 256 << 10
#: How deep below a space's folder its log may be (the archive's own levels).
MAX_DEPTH = 4

T = TypeVar("T")


class FolderError(ResultsError):
    """What is wrong with a results folder: the file, the line (in a log), what."""

    def __init__(self, file: str, what: str, line: int | None = None) -> None:
        self.file, self.what, self.line = file, what, line
        super().__init__(f"{file}:{line}: {what}" if line is not None else f"{file}: {what}")

    def as_json(self) -> dict[str, Any]:
        return {"detail": str(self), "file": self.file, "line": self.line}


def describe(e: ValidationError) -> str:
    """A validation error in a sentence: where in the object, what is wrong, what was there."""
    err = e.errors(include_url=False)[0]
    if err["type"] == "json_invalid":
        return "not JSON: " + err["msg"].removeprefix("Invalid JSON: ")
    where = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err["loc"]).lstrip(".")
    got = repr(err.get("input"))
    got = got if len(got) <= 60 else got[:57] + "..."
    msg = err["msg"].removeprefix("Value error, ")
    what = f"{msg[0].lower()}{msg[1:]}"
    if err["type"] == "model_type" and not where:
        return f"not a JSON object (got {got})"
    more = len(e.errors()) - 1
    return (f"{where}: {what}" if where else what) + (
        f" (got {got})" if err["type"] != "missing" else "") + (
        f"; and {more} more problem{'s' * (more > 1)}" if more else "")


def other_kind(e: ValidationError) -> bool:
    """The line is a JSON object, only of a kind this model does not read (another event)."""
    return any(err["loc"][:1] == ("event",) or err["type"] in ("union_tag_invalid",
                                                                 "union_tag_not_found")
               for err in e.errors())


class Folder:
    """One results folder; every path below it built from checked names."""

    def __init__(self, given: Path) -> None:
        self.shown = str(given).rstrip("/") or "/"
        try:
            self.root = Path(os.path.realpath(given, strict=True))
        except OSError as e:
            raise FolderError(self.shown, f"cannot open the folder ({e.strerror})") from None
        if not self.root.is_dir():
            raise FolderError(self.shown, "not a folder")

    def name(self, *parts: str) -> str:
        """How a path below the folder is shown in messages."""
        return "/".join((self.shown, *parts))

    def _check(self, parts: tuple[str, ...], last: int) -> Path:
        """The path of ``parts`` below the folder, every entry on the way checked: no links,
        folders on the way, and the last of the file type ``last`` (``S_IFREG``, ``S_IFDIR``).
        FileNotFoundError when an entry is missing."""
        path = self.root
        for i, part in enumerate(parts):
            if not part or part in (".", "..") or "/" in part or "\0" in part:
                raise FolderError(self.name(*parts[:i + 1]),
                                  "not a plain name (rune view reads only inside the folder)")
            path = path / part
            try:
                st = os.lstat(path)
            except FileNotFoundError:
                raise
            except OSError as e:
                raise FolderError(self.name(*parts[:i + 1]), f"cannot read ({e.strerror})"
                                  ) from None
            want = last if i == len(parts) - 1 else stat.S_IFDIR
            if stat.S_ISLNK(st.st_mode):
                raise FolderError(self.name(*parts[:i + 1]), "a symbolic link (rune view "
                                  "reads nothing outside the folder, nor through links)")
            if stat.S_IFMT(st.st_mode) != want:
                raise FolderError(self.name(*parts[:i + 1]), _not_a(want, st.st_mode))
        return path

    def is_dir(self, *parts: str) -> bool:
        try:
            self._check(parts, stat.S_IFDIR)
        except FileNotFoundError:
            return False
        return True

    def dirs(self, *parts: str) -> list[str]:
        """The names of the folders in a folder, sorted (links among them refused when used)."""
        return sorted(e.name for e in self._entries(parts) if e.is_dir(follow_symlinks=False))

    def _entries(self, parts: tuple[str, ...]) -> list[os.DirEntry[str]]:
        try:
            with os.scandir(self._check(parts, stat.S_IFDIR)) as it:
                return sorted(it, key=lambda e: e.name)
        except OSError as e:
            raise FolderError(self.name(*parts), f"cannot read ({e.strerror})") from None

    def find(self, name: str, *parts: str) -> tuple[str, ...] | None:
        """The first file called ``name`` anywhere below the folder ``parts`` (sorted path
        order, at most :data:`MAX_DEPTH` levels down), or None. A link on the way is refused."""
        found: list[tuple[str, ...]] = []

        def walk(at: tuple[str, ...], depth: int) -> None:
            for e in self._entries(at):
                if e.is_symlink():
                    raise FolderError(self.name(*at, e.name), "a symbolic link (rune view "
                                      "reads nothing outside the folder, nor through links)")
                if e.name == name:
                    mode = e.stat(follow_symlinks=False).st_mode
                    if not stat.S_ISREG(mode):
                        raise FolderError(self.name(*at, e.name), _not_a(stat.S_IFREG, mode))
                    found.append((*at, e.name))
                elif e.is_dir(follow_symlinks=False) and depth < MAX_DEPTH:
                    walk((*at, e.name), depth + 1)

        if not self.is_dir(*parts):
            return None
        walk(parts, 0)
        return min(found) if found else None

    def open(self, *parts: str) -> int:
        """A file descriptor of the regular file ``parts``, read-only; FileNotFoundError if it
        is not there."""
        path = self._check(parts, stat.S_IFREG)
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
        except FileNotFoundError:
            raise
        except OSError as e:
            raise FolderError(self.name(*parts), f"cannot read ({e.strerror})") from None
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):  # swapped since the check
            os.close(fd)
            raise FolderError(self.name(*parts), _not_a(stat.S_IFREG, mode))
        return fd

    def json(self, adapter: TypeAdapter[T], *parts: str) -> T:
        """A small JSON file, validated by ``adapter``."""
        fd = self.open(*parts)
        try:
            size = os.fstat(fd).st_size
            if size > MAX_JSON_BYTES:
                raise FolderError(self.name(*parts), f"{size:,} bytes: more than a results "
                                  f"folder's {MAX_JSON_BYTES >> 20} MiB")
            data = _read(fd, 0, size)
        finally:
            os.close(fd)
        if not data.strip():
            raise FolderError(self.name(*parts), "empty")
        try:
            return adapter.validate_json(data)
        except ValidationError as e:
            raise FolderError(self.name(*parts), describe(e), _json_line(e, data)) from None


def _not_a(want: int, mode: int) -> str:
    kind = ("a folder" if stat.S_ISDIR(mode) else "a regular file" if stat.S_ISREG(mode)
            else "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode)
            else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "not a file")
    return f"{kind}, not {'a folder' if want == stat.S_IFDIR else 'a regular file'}"


def _json_line(e: ValidationError, data: bytes) -> int | None:
    """The line of a JSON syntax error (pydantic says "at line L column C")."""
    err = e.errors(include_url=False)[0]
    if err["type"] != "json_invalid":
        return None
    words = err["msg"].split(" at line ")
    try:
        return int(words[-1].split()[0]) if len(words) > 1 else None
    except ValueError:
        return None


def _read(fd: int, offset: int, size: int) -> bytes:
    parts, at = [], offset
    while at < offset + size:
        chunk = os.pread(fd, min(CHUNK_BYTES, offset + size - at), at)
        if not chunk:
            break
        parts.append(chunk)
        at += len(chunk)
    return b"".join(parts)


class JsonLines:
    """One JSON-lines log of the folder, read by byte offset (``os.pread``: no shared file
    position, so readers in several threads do not disturb each other). Its size is taken when
    it is opened: what is appended later is not read."""

    def __init__(self, folder: Folder, *parts: str) -> None:
        self.name = folder.name(*parts)
        self.fd = -1  # until open
        self.fd = folder.open(*parts)
        self.size = os.fstat(self.fd).st_size

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def __del__(self) -> None:
        self.close()

    def lines(self, start: int = 0) -> Iterator[tuple[int, bytes, bool]]:
        """``(offset, line, last)`` from the line starting at ``start`` on; ``last``: the
        file's last line has no newline (a write the run may not have finished). Read in
        chunks that grow from 4 KiB (a bisection's probe reads a line or two) to
        :data:`CHUNK_BYTES`."""
        at, pos, rest, size = start, start, b"", 4096
        while pos < self.size:
            chunk = os.pread(self.fd, min(size, self.size - pos), pos)
            if not chunk:  # shorter than it was
                self.size = pos
                break
            pos, size = pos + len(chunk), min(2 * size, CHUNK_BYTES)
            lines = (rest + chunk).split(b"\n")
            rest = lines.pop()
            for line in lines:
                if len(line) > MAX_LINE_BYTES:
                    raise self.error(at, f"a line longer than {MAX_LINE_BYTES:,} bytes")
                yield at, line, False
                at += len(line) + 1
            if len(rest) > MAX_LINE_BYTES:
                raise self.error(at, f"a line longer than {MAX_LINE_BYTES:,} bytes")
        if rest:
            yield at, rest, True

    def matching(self, pattern: re.Pattern[bytes]) -> Iterator[tuple[int, bytes, bool]]:
        """Like :meth:`lines`, only the lines ``pattern`` finds something in: searched a chunk
        at a time, so the lines without it cost no Python at all."""
        buf, at, pos = b"", 0, 0  # buf[0] is at file offset ``at``
        while pos < self.size:
            chunk = os.pread(self.fd, min(CHUNK_BYTES, self.size - pos), pos)
            if not chunk:
                break
            pos += len(chunk)
            buf += chunk
            whole = buf.rfind(b"\n") + 1 if pos < self.size else len(buf)
            if not whole and len(buf) > MAX_LINE_BYTES:
                raise self.error(at, f"a line longer than {MAX_LINE_BYTES:,} bytes")
            done = -1
            for m in pattern.finditer(buf, 0, whole):
                if m.start() < done:
                    continue  # the line was handed on already
                start = buf.rfind(b"\n", 0, m.start()) + 1
                end = buf.find(b"\n", m.end())
                end = whole if end < 0 else end
                yield at + start, buf[start:end], end == len(buf) and pos >= self.size
                done = end
            at, buf = at + whole, buf[whole:]

    def line_start(self, offset: int) -> int:
        """The offset of the first line that starts at or after ``offset``."""
        if offset <= 0:
            return 0
        for at, tail, _ in self.lines(offset - 1):  # from the byte before: a line's tail
            return min(at + len(tail) + 1, self.size)
        return self.size

    def line_number(self, offset: int) -> int:
        """The line (from 1) at byte ``offset``: counted only when an error names it."""
        count, at = 1, 0
        while at < offset:
            chunk = os.pread(self.fd, min(CHUNK_BYTES, offset - at), at)
            if not chunk:
                break
            count += chunk.count(b"\n")
            at += len(chunk)
        return count

    def error(self, offset: int, what: str) -> FolderError:
        return FolderError(self.name, what, self.line_number(offset))

    def parse(self, adapter: TypeAdapter[T], offset: int, line: bytes, last: bool) -> T | None:
        """The line as ``adapter``'s model; None when it is blank, of another kind (another
        event), or the unfinished last line of the file; a FolderError naming the line when it
        is not one the model accepts."""
        try:
            return adapter.validate_json(line)
        except ValidationError as e:
            if not line.strip() or (last and e.errors()[0]["type"] == "json_invalid"):
                return None
            if other_kind(e):
                return None
            # the line's own position is the file's line: "at column C" is enough
            raise self.error(offset, describe(e).replace(" at line 1 column ", " at column ")
                             ) from None
