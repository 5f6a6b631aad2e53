"""Optional post-steps that shorten a found path without giving up its guarantees.

The planner's raw paths wander through random milestones. Two greedy steps make them direct:

* ``shortcut`` re-times the path with top-speed edges to the farthest waypoint it can see
  (the thesis' Algorithm 2 idea — go straight when the way is clear — applied along the path);
* ``tighten`` pulls each interior waypoint toward the chord of its neighbours, keeping every
  segment's slack (the time it spends beyond top speed, e.g. waiting) so waits stay where they
  were needed.

Both accept a change only when *every* edge of the new path (and the stay at the destination) is
collision free and the arrival is not later, so they never return an unsafe or slower path.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from robot.planner.collision import CollisionWorld

Array = NDArray[np.float64]

#: Fractions of the way toward the chord that ``tighten`` tries, largest first.
_PULLS = (1.0, 0.5, 0.2)


def _edges_and_stay(path: Array, first: int, hold: float | None) -> tuple[Array, ...]:
    """Edges ``first..end`` of ``path`` plus the stay at its end, as edges_free arguments."""
    p, t = path[first:, 1:], path[first:, 0]
    stay_until = np.inf if hold is None else t[-1] + hold
    p0 = np.vstack([p[:-1], p[-1:]])
    p1 = np.vstack([p[1:], p[-1:]])
    return p0, np.append(t[:-1], t[-1]), p1, np.append(t[1:], stay_until)


def path_free(path: Array, world: CollisionWorld, hold_after_arrival: float | None) -> bool:
    """True if every edge of ``path`` and the stay at its end are collision free."""
    return bool(world.edges_free(*_edges_and_stay(path, 0, hold_after_arrival)).all())


def tighten(
    path: Array,
    world: CollisionWorld,
    vmax: float,
    hold_after_arrival: float | None,
    rounds: int = 2,
) -> Array:
    """Move interior waypoints toward the straight line while the path stays free and faster."""
    for _ in range(rounds):
        improved = False
        for k in range(1, len(path) - 1):
            candidate = _pulled(path, k, vmax, world, hold_after_arrival)
            if candidate is not None:
                path, improved = candidate, True
        if not improved:
            break
    return path


def _pulled(
    path: Array, k: int, vmax: float, world: CollisionWorld, hold: float | None
) -> Array | None:
    a, p, b = path[k - 1, 1:], path[k, 1:], path[k + 1, 1:]
    chord = b - a
    cc = float(chord @ chord)
    s = 0.0 if cc == 0 else float(np.clip((p - a) @ chord / cc, 0.0, 1.0))
    target = a + s * chord
    if np.hypot(*(target - p)) < 1e-6:
        return None
    candidates = []
    for frac in _PULLS:
        moved = path.copy()
        moved[k, 1:] = p + frac * (target - p)
        moved = _retimed(moved, path, vmax, k)
        if moved[-1, 0] < path[-1, 0] - 1e-9:
            candidates.append(moved)
    if not candidates:
        return None
    # Edges before k - 1 keep their timing; check the rest of every candidate in one batch.
    parts = [_edges_and_stay(c, k - 1, hold) for c in candidates]
    free = world.edges_free(*(np.concatenate(col) for col in zip(*parts, strict=True)))
    size = len(parts[0][1])
    for i, candidate in enumerate(candidates):
        if free[i * size : (i + 1) * size].all():
            return candidate
    return None


def _retimed(candidate: Array, original: Array, vmax: float, moved: int) -> Array:
    """Times from waypoint ``moved`` on: length / vmax + the original segment's slack.

    Earlier waypoints keep their original times exactly (their edges are not re-checked).
    """
    old_len = np.linalg.norm(np.diff(original[moved - 1 :, 1:], axis=0), axis=1)
    slack = np.maximum(np.diff(original[moved - 1 :, 0]) - old_len / vmax, 0.0)
    new_len = np.linalg.norm(np.diff(candidate[moved - 1 :, 1:], axis=0), axis=1)
    out = candidate.copy()
    out[:moved, 0] = original[:moved, 0]
    out[moved:, 0] = original[moved - 1, 0] + np.cumsum(new_len / vmax + slack)
    return out


def shortcut(
    path: Array, world: CollisionWorld, vmax: float, hold_after_arrival: float | None
) -> Array:
    """Greedy re-timing of a valid path with direct top-speed edges; never returns a worse one.

    From the current point, jump to the farthest later waypoint that a collision-free top-speed
    edge reaches (the destination also needs a safe stay). If none can, wait at the current
    waypoint until the original path's time there and follow the original edge, which is known
    to be safe from that time on. If even that wait collides, the original path is returned.
    """
    last = len(path) - 1
    out = [path[0]]
    i, tc = 0, float(path[0, 0])
    while i < last:
        j = _farthest_reachable(path, i, tc, world, vmax, hold_after_arrival)
        if j is not None:
            tc += float(np.hypot(*(path[j, 1:] - path[i, 1:]))) / vmax
            out.append(np.array([tc, *path[j, 1:]]))
            i = j
            continue
        if tc < path[i, 0]:
            if not world.edge_free(path[i, 1:], tc, path[i, 1:], float(path[i, 0])):
                return path
            out.append(path[i].copy())
        out.append(path[i + 1].copy())
        i, tc = i + 1, float(path[i + 1, 0])
    result = np.array(out)
    return result if result[-1, 0] <= path[-1, 0] else path


def _farthest_reachable(
    path: Array, i: int, tc: float, world: CollisionWorld, vmax: float, hold: float | None
) -> int | None:
    js = np.arange(i + 1, len(path))
    targets = path[js, 1:]
    here = path[i, 1:]
    gap = np.linalg.norm(targets - here, axis=1)
    t_arr = tc + gap / vmax
    # Re-timing never makes a waypoint later; a jump that reaches it no sooner gains nothing
    # unless it skips waypoints.
    useful = (t_arr < path[js, 0] - 1e-12) | (js > i + 1)
    ok = useful & world.edges_free(
        np.repeat(here[None], len(js), 0), np.full(len(js), tc), targets, t_arr
    )
    if ok[-1]:
        until = None if hold is None else t_arr[-1] + hold
        ok[-1] = world.hold_free(targets[-1], float(t_arr[-1]), until)
    hits = np.flatnonzero(ok)
    return int(js[hits[-1]]) if len(hits) else None
