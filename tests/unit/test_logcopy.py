"""The spaces' logs copied out as they stop: each once, a few at a time, untrusted names dropped,
what follows a copy only after it went well."""

from __future__ import annotations

import io
import tarfile
import threading

import pytest

from rune_master.site.logcopy import LOG_COPY_CONCURRENCY, LogCopy


def _tar(files: dict[str, bytes], link: str | None = None) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        if link:
            info = tarfile.TarInfo(link)
            info.type, info.linkname = tarfile.SYMTYPE, "/etc/passwd"
            tar.addfile(info)
    return buf.getvalue()


def test_each_space_is_copied_once_and_only_what_lies_below_its_folder(tmp_path):
    asked: list[str] = []

    def archive(space: str) -> bytes | None:
        asked.append(space)
        if space == "gone":
            return None  # no container any more: nothing to copy
        return _tar({f"rune/{space}.jsonl": b'{"event":"step"}\n', "rune/../../escape": b"x"},
                    link="rune/passwd")

    copy = LogCopy(tmp_path, archive)
    copy.copy("rb01")
    copy.copy("rb01")  # the stop said so, then the end asks for every space again
    progress: list[tuple[int, int]] = []
    copy.finish(["map_manager", "rb01", "gone"], lambda what, d, t: progress.append((d, t)))
    assert sorted(asked) == ["gone", "map_manager", "rb01"]
    assert (tmp_path / "rb01" / "rb01.jsonl").read_bytes() == b'{"event":"step"}\n'
    assert (tmp_path / "map_manager" / "map_manager.jsonl").exists()
    assert not (tmp_path / "gone").exists()
    assert sorted(p.name for p in tmp_path.rglob("*")) == [
        "map_manager", "map_manager.jsonl", "rb01", "rb01.jsonl"]
    assert progress[-1] == (3, 3)


def test_copies_overlap_and_a_failure_is_raised_once_the_others_are_done(tmp_path):
    running, peak, lock = [0], [0], threading.Lock()
    # each copy waits until LOG_COPY_CONCURRENCY are in flight (8 copies: two rounds), so
    # the overlap is what LogCopy does, not how the threads happened to be scheduled
    together = threading.Barrier(LOG_COPY_CONCURRENCY, timeout=10)

    def archive(space: str) -> bytes:
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        try:
            together.wait()
        except threading.BrokenBarrierError:
            raise AssertionError(f"{space}: {running[0]} copies in flight at once, never "
                                 f"{LOG_COPY_CONCURRENCY}") from None
        with lock:
            running[0] -= 1
        if space == "rb03":
            raise OSError("the engine said no")
        return _tar({f"rune/{space}.jsonl": b"{}\n"})

    spaces = [f"rb{i:02d}" for i in range(1, 9)]
    then: list[str] = []

    def remove(space: str) -> None:  # what follows a copy: its logs are out by now
        assert (tmp_path / space / f"{space}.jsonl").exists()
        then.append(space)

    with pytest.raises(OSError, match="the engine said no"):
        LogCopy(tmp_path, archive, then=remove).finish(spaces)
    assert peak[0] == LOG_COPY_CONCURRENCY
    assert sorted(p.name for p in tmp_path.iterdir()) == [s for s in spaces if s != "rb03"]
    # a space whose copy failed keeps its container (the experiment's removal takes it)
    assert sorted(then) == [s for s in spaces if s != "rb03"]
