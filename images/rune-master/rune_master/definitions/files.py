"""Reading an input file (a scenario or a RUNE definition) without trusting what the path is.

A path may name anything: a FIFO (an open would block until a writer comes), a device
(``/dev/zero`` never ends), a file of gigabytes, a path with a NUL byte. Every input file is
read here: opened without blocking, checked to be a regular file of at most
:data:`MAX_INPUT_BYTES`, and decoded as UTF-8; anything else is a :class:`DefinitionError` at the
file's ``1:1`` that says what the path is, never what it holds.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from rune_master.definitions.errors import DefinitionError

#: The largest input file read (the shipped scenarios are under 6 KB; a thousand robots listed
#: one by one take about 80 KB, and a random layout of any size a few lines).
MAX_INPUT_BYTES = 256 * 1024


def utf8_size(text: str) -> int:
    return len(text.encode("utf-8", "surrogatepass"))


def too_large(size: int, what: str) -> str:
    return (f"{what} is {size:,} bytes; at most {MAX_INPUT_BYTES:,} are read (large layouts "
            "fit in a few lines with random:)")


def _open_regular(file: str) -> int | None:
    """An fd of the regular file ``file``, opened without blocking; None for anything else."""
    try:
        fd = os.open(file, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except (OSError, ValueError):
        return None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        return None
    return fd


def read_head(path: str | Path, size: int) -> str | None:
    """The first ``size`` bytes of a regular file as text (bad bytes replaced), or None when
    ``path`` is no regular file that can be read (to tell a file's kind by its first words)."""
    fd = _open_regular(str(path))
    if fd is None:
        return None
    try:
        return os.read(fd, size).decode("utf-8", errors="replace")
    except OSError:
        return None
    finally:
        os.close(fd)


def read_input(path: str | Path, what: str) -> str:
    """The text of the regular file ``path``; ``what`` names it in errors (``scenario file``)."""
    file = str(path)

    def refuse(message: str) -> DefinitionError:
        return DefinitionError.at(file, 1, 1, f"cannot read {what}: {message}")

    if "\0" in file:
        raise refuse("the path contains a NUL byte")
    try:
        # O_NONBLOCK: opening a FIFO with no writer returns at once instead of waiting for one.
        fd = os.open(file, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise refuse(exc.strerror or str(exc)) from None
    try:
        info = os.fstat(fd)
        if stat.S_ISDIR(info.st_mode):
            raise refuse("it is a directory")
        if not stat.S_ISREG(info.st_mode):
            raise refuse("not a regular file")
        if info.st_size > MAX_INPUT_BYTES:
            raise refuse(too_large(info.st_size, "it"))
        data = os.read(fd, MAX_INPUT_BYTES + 1)
        if len(data) > MAX_INPUT_BYTES:  # it grew while we looked
            raise refuse(too_large(len(data), "it"))
    except OSError as exc:
        raise refuse(exc.strerror or str(exc)) from None
    finally:
        os.close(fd)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise refuse(f"not UTF-8 text (byte {exc.start})") from None
