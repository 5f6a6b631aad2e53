"""Random placement of robots and obstacles for the large scenarios (thesis Table 6.7).

The thesis let the Map Manager place 50 (55) and 100 (110) robots "at random in the range". Here
placement is a pure function of the scenario's ``random`` section and an injected
``numpy.random.Generator`` (seeded from ``random.seed``), so a scenario file names one concrete,
repeatable layout and :func:`rune_master.definitions.load_scenario` returns it expanded.

Rules, in drawing order (rejection sampling, batches of candidates per object):

1. obstacles: radius uniform in ``obstacle_radius``, centre uniform in the square
   [-range/2, range/2]² with the whole disc inside; clear of every other obstacle and of every
   fixed robot's source and destination;
2. sources: clear of every obstacle and every other source (robot radii + ``margin``);
3. destinations: likewise clear of obstacles and of every other destination, and at least
   ``min_travel`` from the robot's own source. A destination may lie on another robot's source,
   as in the thesis' own scenario 3.

"Clear" means the discs are at least ``margin`` apart; so two sources are at least two radii plus
the margin apart. Generated robots are numbered ``rb01`` … (zero-padded to at least two digits,
skipping ids the file lists) and get priority = their number + the highest fixed priority, so a
higher id plans first.
"""

from __future__ import annotations

import numpy as np

from rune_master.definitions.scenario_schema import RandomModel
from runespace.scenario import Circle, Obstacle, Robot

_BATCH = 32
_MAX_BATCHES = 400


class PlacementError(ValueError):
    """The field is too crowded to place an object under the rules."""


class _Discs:
    """Placed discs of one layer (obstacles, sources or destinations)."""

    def __init__(self) -> None:
        self.xy = np.empty((0, 2))
        self.r = np.empty(0)

    def add(self, xy: np.ndarray, r: float) -> None:
        self.xy = np.vstack([self.xy, xy[None, :]])
        self.r = np.append(self.r, r)

    def clear(self, cand: np.ndarray, r: float, margin: float) -> np.ndarray:
        """Which candidate centres (rows of ``cand``) keep a disc of radius ``r`` clear."""
        if len(self.r) == 0:
            return np.ones(len(cand), dtype=bool)
        d = np.linalg.norm(cand[:, None, :] - self.xy[None, :, :], axis=2)
        return np.all(d >= self.r[None, :] + r + margin, axis=1)


def _draw(
    rng: np.random.Generator, half: float, r: float, what: str, checks: list[tuple[_Discs, float]],
    margin: float, near: tuple[np.ndarray, float] | None = None,
) -> np.ndarray:
    """One centre for a disc of radius ``r`` that passes every check."""
    if r >= half:
        raise PlacementError(f"{what}: radius {r} does not fit in the range")
    for _ in range(_MAX_BATCHES):
        cand = np.round(rng.uniform(-half + r, half - r, size=(_BATCH, 2)), 2)
        ok = np.ones(_BATCH, dtype=bool)
        for discs, radius in checks:
            ok &= discs.clear(cand, radius, margin)
        if near is not None:
            ok &= np.linalg.norm(cand - near[0], axis=1) >= near[1]
        hits = np.flatnonzero(ok)
        if len(hits):
            return cand[hits[0]]
    raise PlacementError(f"{what}: no free place after {_BATCH * _MAX_BATCHES} tries; "
                         "the range is too crowded (fewer objects, a larger range or margin 0)")


def _ids(prefix: str, count: int, taken: set[str]) -> list[str]:
    """``count`` ids ``prefix01`` … numbered from 1, skipping ids the file already uses."""
    width = max(2, len(str(count)))
    ids: list[str] = []
    n = 0
    while len(ids) < count:
        n += 1
        candidate = f"{prefix}{n:0{width}d}"
        if candidate not in taken:
            ids.append(candidate)
    return ids


def place_random(
    spec: RandomModel, rng: np.random.Generator, *, robot_radius: float, max_velocity: float,
    fixed_robots: tuple[Robot, ...] = (), fixed_obstacles: tuple[Obstacle, ...] = (),
) -> tuple[tuple[Robot, ...], tuple[Obstacle, ...]]:
    """The robots and obstacles ``spec`` asks for, placed around the fixed ones."""
    half, m = spec.range / 2.0, spec.margin
    obstacles, sources, dests = _Discs(), _Discs(), _Discs()
    for ob in fixed_obstacles:
        obstacles.add(np.array(ob.position), ob.radius)
    for rb in fixed_robots:
        sources.add(np.array(rb.source), rb.radius)
        dests.add(np.array(rb.destination), rb.radius)
    taken = {rb.id for rb in fixed_robots} | {ob.id for ob in fixed_obstacles}
    new_obstacles = []
    for oid in _ids(spec.obstacle_prefix, spec.obstacles, taken):
        r = round(float(rng.uniform(*spec.obstacle_radius)), 3)
        xy = _draw(rng, half, r, f"obstacle {oid}", [(obstacles, r), (sources, r), (dests, r)], m)
        obstacles.add(xy, r)
        new_obstacles.append(Obstacle(oid, Circle(r), _point(xy)))
    first = max((rb.priority for rb in fixed_robots), default=0)
    new_robots = []
    for n, rid in enumerate(_ids(spec.robot_prefix, spec.robots, taken), start=1):
        r = robot_radius
        src = _draw(rng, half, r, f"robot {rid} source", [(obstacles, r), (sources, r)], m)
        sources.add(src, r)
        dst = _draw(rng, half, r, f"robot {rid} destination", [(obstacles, r), (dests, r)], m,
                    near=(src, spec.min_travel))
        dests.add(dst, r)
        new_robots.append(Robot(rid, first + n, r, _point(src), _point(dst), max_velocity))
    return tuple(new_robots), tuple(new_obstacles)


def _point(xy: np.ndarray) -> tuple[float, float]:
    """Centres are drawn at centimetre precision, so layouts print and compare cleanly."""
    return (round(float(xy[0]), 2), round(float(xy[1]), 2))
