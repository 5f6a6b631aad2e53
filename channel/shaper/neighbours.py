"""Room in the host's ARP table for every robot's entry of every peer.

Linux keeps ONE IPv4 neighbour table for all network namespaces, and its garbage-collection
thresholds (``net.ipv4.neigh.default.gc_thresh2``/``gc_thresh3``, 512/1024 by default, settable
only in the initial netns) count the entries of every namespace together. Each robot's netns
needs an entry per peer it talks to, so a run of n robots needs up to n·(n−1): 2,450 at 50
robots. Past ``gc_thresh3`` the kernel refuses to create a neighbour ("neighbor table
overflow!") and drops the packet after the shaper has passed it, before any qdisc sees it;
a pair whose first packet came too late never gets an entry and never delivers, although its
ΔQ says it is connected (50 robots: 1,058 of 2,450 pairs dead). Past ``gc_thresh2`` forced
GC evicts idle entries and every pair re-ARPs.

So attach raises both thresholds to hold the attached pairs plus ``HEADROOM`` for everything
else on the host (the management network, Docker's bridges). Writing the sysctl is a host-wide
side effect, made only when the current values are too small; it goes through an injected
read/write pair so tests need no root. A run never lowers them (another run may need them), but
the value found before the first raise is recorded in ``RECORD`` (under /run: it outlives a
killed master and goes with a reboot, as the sysctl does), so that ``rune down``, which ends
every run, puts it back (so does the teardown of a run that leaves no other experiment's
container on the engine), and ``rune verify`` reports it while it is raised.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

SYSCTL = "/proc/sys/net/ipv4/neigh/default/gc_thresh{}"
#: Entries left for the host's other neighbours, beyond the robots' pairs.
HEADROOM = 256
#: The kernel's defaults, assumed where the sysctl cannot be read (not the initial netns).
KERNEL_DEFAULTS = {2: 512, 3: 1024}
#: The values before the testbed first raised them: sysctl path → value.
RECORD = Path("/run/rune-testbed/neighbour-thresholds.json")

ReadSysctl = Callable[[str], int]
WriteSysctl = Callable[[str, int], None]


def thresholds_needed(pairs: int, current: Mapping[int, int]) -> dict[int, int]:
    """The gc_thresh values (2 and 3) to raise so ``pairs`` entries fit; empty if they do.

    gc_thresh2 must hold them all (no forced GC of live pairs), gc_thresh3 (the hard limit)
    twice that, for entries that are created while old ones wait to be collected.
    """
    if pairs < 0:
        raise ValueError(f"pair count must be ≥ 0, got {pairs}")
    soft = pairs + HEADROOM
    wanted = {2: soft, 3: 2 * soft}
    return {k: v for k, v in wanted.items() if current[k] < v}


def read_sysctl(path: str) -> int:
    with open(path) as f:
        return int(f.read().split()[0])


def write_sysctl(path: str, value: int) -> None:
    with open(path, "w") as f:
        f.write(f"{value}\n")


@dataclass
class NeighbourTable:
    """Raises the host's ARP-table thresholds as senders are attached."""

    read: ReadSysctl = read_sysctl
    write: WriteSysctl = write_sysctl
    present: Callable[[], bool] = lambda: os.path.exists(SYSCTL.format(3))
    record: Path | None = RECORD  # None: do not record (tests with fake sysctls)

    def ensure(self, pairs: int) -> dict[int, int]:
        """Make room for ``pairs`` neighbour entries; returns what it raised (k → value).

        Outside the initial network namespace the setting is not there to read or write (a
        node's own namespace, as in ``tests/multihost``): it is the host's, and whoever runs in
        the host's namespace raises it (the master does, for the pairs of the whole run).
        """
        if not self.present():
            return {}
        current = {}
        for k, default in KERNEL_DEFAULTS.items():
            try:
                current[k] = self.read(SYSCTL.format(k))
            except (OSError, ValueError):
                current[k] = default
        raise_to = thresholds_needed(pairs, current)
        if raise_to and self.record is not None:
            _remember(self.record, {SYSCTL.format(k): current[k] for k in raise_to})
        try:
            for k in sorted(raise_to, reverse=True):  # thresh3 first: keep thresh2 ≤ thresh3
                self.write(SYSCTL.format(k), raise_to[k])
        except (OSError, ValueError) as err:
            raise OSError(
                f"the host's ARP table must hold {pairs} robot pairs: set "
                f"net.ipv4.neigh.default.gc_thresh2 ≥ {pairs + HEADROOM} and gc_thresh3 ≥ "
                f"{2 * (pairs + HEADROOM)} in the host's network namespace ({err})"
            ) from err
        return raise_to


def _recorded(record: Path) -> dict[str, int]:
    try:
        return {str(k): int(v) for k, v in json.loads(record.read_text()).items()}
    except (OSError, ValueError, AttributeError):
        return {}


def _remember(record: Path, before: Mapping[str, int]) -> None:
    """Keep the first value seen of each sysctl (a later raise must not overwrite it)."""
    kept = _recorded(record)
    merged = {**before, **kept}
    if merged != kept:
        record.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(json.dumps(merged))


def raised(record: Path = RECORD, read: ReadSysctl = read_sysctl) -> dict[str, tuple[int, int]]:
    """The thresholds still above what they were before the testbed: path → (before, now)."""
    out = {}
    for path, before in _recorded(record).items():
        try:
            now = read(path)
        except (OSError, ValueError):
            continue
        if now != before:
            out[path] = (before, now)
    return out


def restore(record: Path = RECORD, read: ReadSysctl = read_sysctl,
            write: WriteSysctl = write_sysctl) -> dict[str, int]:
    """Put back what the testbed raised (when no run needs it: ``rune down``); returns what it
    wrote. What cannot be written stays recorded, to be reported."""
    changed = raised(record, read)
    written = {}
    # thresh2 first going down: keep thresh2 ≤ thresh3 at every moment
    for path in sorted(changed):
        try:
            write(path, changed[path][0])
            written[path] = changed[path][0]
        except (OSError, ValueError):
            pass
    if written.keys() == changed.keys():
        record.unlink(missing_ok=True)
    return written
