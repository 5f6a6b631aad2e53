"""Room in the host's ARP table: the thresholds attach raises, with the sysctl faked out."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from fakes import FakeNetns

from channel.shaper import NetemShaper, ShaperError
from channel.shaper.neighbours import (
    HEADROOM,
    KERNEL_DEFAULTS,
    SYSCTL,
    NeighbourTable,
    raised,
    restore,
    thresholds_needed,
)


class FakeSysctl:
    def __init__(self, values: dict[int, int] | None, writable: bool = True) -> None:
        self.values = None if values is None else {SYSCTL.format(k): v for k, v in values.items()}
        self.writable = writable
        self.writes: list[tuple[str, int]] = []

    def read(self, path: str) -> int:
        if self.values is None:
            raise FileNotFoundError(path)
        return self.values[path]

    def write(self, path: str, value: int) -> None:
        if not self.writable:
            raise PermissionError(13, "Permission denied", path)
        self.writes.append((path, value))
        if self.values is not None:
            self.values[path] = value

    def table(self, present: bool = True, record: Path | None = None) -> NeighbourTable:
        return NeighbourTable(read=self.read, write=self.write, present=lambda: present,
                              record=record)


def test_small_runs_fit_the_kernel_defaults() -> None:
    assert thresholds_needed(90, KERNEL_DEFAULTS) == {}  # 10 robots


def test_fifty_robots_need_more_than_the_default_hard_limit() -> None:
    pairs = 50 * 49
    assert thresholds_needed(pairs, KERNEL_DEFAULTS) == {
        2: pairs + HEADROOM,
        3: 2 * (pairs + HEADROOM),
    }


def test_thresholds_are_never_lowered() -> None:
    assert thresholds_needed(2450, {2: 100_000, 3: 4000}) == {3: 2 * (2450 + HEADROOM)}


def test_ensure_writes_only_what_is_too_small_hard_limit_first() -> None:
    sysctl = FakeSysctl({2: 512, 3: 1024})
    raised = sysctl.table().ensure(2450)
    assert raised == {2: 2706, 3: 5412}
    assert sysctl.writes == [(SYSCTL.format(3), 5412), (SYSCTL.format(2), 2706)]
    assert sysctl.table().ensure(2450) == {}  # already enough: no second write


def test_unreadable_sysctl_assumes_the_defaults() -> None:
    sysctl = FakeSysctl(None, writable=False)
    assert sysctl.table().ensure(12) == {}  # nothing to raise: no write, no error
    with pytest.raises(OSError, match="gc_thresh3 ≥ 5412"):
        sysctl.table().ensure(2450)


def test_outside_the_hosts_namespace_the_setting_is_the_hosts_to_make() -> None:
    sysctl = FakeSysctl({2: 512, 3: 1024}, writable=False)
    assert sysctl.table(present=False).ensure(9900) == {}  # a node's netns: not there at all
    assert sysctl.writes == []


def test_the_value_before_the_first_raise_is_recorded_and_put_back(tmp_path) -> None:
    record = tmp_path / "thresholds.json"
    sysctl = FakeSysctl({2: 512, 3: 1024})
    sysctl.table(record=record).ensure(2450)  # 50 robots
    sysctl.table(record=record).ensure(9900)  # then 100: the first values stay recorded
    t2, t3 = SYSCTL.format(2), SYSCTL.format(3)
    assert raised(record, sysctl.read) == {t2: (512, 10156), t3: (1024, 20312)}
    assert restore(record, sysctl.read, sysctl.write) == {t2: 512, t3: 1024}
    assert sysctl.writes[-2:] == [(t2, 512), (t3, 1024)]  # thresh2 first on the way down
    assert sysctl.values == {t2: 512, t3: 1024} and not record.exists()
    assert raised(record, sysctl.read) == {}


def test_what_cannot_be_put_back_stays_recorded(tmp_path) -> None:
    record = tmp_path / "thresholds.json"
    sysctl = FakeSysctl({2: 512, 3: 1024})
    sysctl.table(record=record).ensure(2450)
    sysctl.writable = False
    assert restore(record, sysctl.read, sysctl.write) == {}
    assert record.exists() and len(raised(record, sysctl.read)) == 2


def shaper_with(table: NeighbourTable) -> NetemShaper:
    return NetemShaper(neighbours=table)


def ns() -> FakeNetns:
    return FakeNetns(f"/proc/{os.getpid()}/ns/net")


def peers_of(me: int, n: int) -> dict[str, str]:
    return {f"r{j}": f"10.0.{j // 250}.{j % 250 + 1}" for j in range(n) if j != me}


def test_attach_makes_room_for_every_pair_attached_so_far() -> None:
    sysctl = FakeSysctl({2: 512, 3: 1024})
    shaper = shaper_with(sysctl.table())
    n = 30
    for i in range(n):
        shaper.attach(f"r{i}", ns(), "eth1", peers_of(i, n))
    soft = sysctl.values[SYSCTL.format(2)]  # type: ignore[index]
    assert soft >= n * (n - 1) + HEADROOM
    assert sysctl.values[SYSCTL.format(3)] >= 2 * soft  # type: ignore[index]


def test_attach_fails_loudly_when_the_table_cannot_grow() -> None:
    shaper = shaper_with(FakeSysctl({2: 512, 3: 1024}, writable=False).table())
    shaper.attach("r0", ns(), "eth1", peers_of(0, 200))
    with pytest.raises(ShaperError, match="node r1: the host's ARP table must hold 398"):
        shaper.attach("r1", ns(), "eth1", peers_of(1, 200))
    assert shaper.attached() == ["r0"]
