"""The master's ΔQ over the pairs in reach against the full computation over every pair.

Each shipped scenario is replayed from positions (every robot straight at its destination at
its maximum speed, leaving the field on arrival as ``on_arrival: leave`` has it), no
containers: at every step the quantised ΔQ the shaper receives from the master's table
(:meth:`DeltaQTable.step`, which computes only the pairs in reach) must be the one the full
computation gives (:meth:`WlanModel.step` over all n² pairs, then the CONDUITs, then the
shaper's quantisation), and so must the unquantised ΔQ of every linked pair, bit for bit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from channel import connected
from channel.shaper.base import quantise_step
from channel.shaper.batch import quantise_arrays
from rune_master.definitions import load_experiment
from rune_master.step.deltaq import DeltaQTable, wlan_model

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
SHIPPED = sorted(p.name for p in SCENARIOS.iterdir() if (p / "scenario.yaml").exists())


def trajectory(scenario, step_s: float):
    """Positions and velocities per step: straight at the destination at full speed; a robot
    that has arrived is gone from the report (it left the field). A free-running robot goes
    along its own trajectory (``free.trajectory``), there until its end."""
    ids = list(scenario.robot_ids)
    pos = np.array([r.source for r in scenario.robots], dtype=float)
    dst = np.array([r.destination for r in scenario.robots], dtype=float)
    speed = np.array([r.max_velocity for r in scenario.robots], dtype=float)[:, None]
    free = {i: np.array(r.free.trajectory) for i, r in enumerate(scenario.robots) if r.free}
    here = np.ones(len(ids), dtype=bool)
    here[list(free)] = False  # the free ones are not waited for: their trajectories end
    t, until = 0.0, max((w[-1, 0] for w in free.values()), default=0.0)
    while here.any() or t <= until:
        to_go = dst - pos
        dist = np.linalg.norm(to_go, axis=1, keepdims=True)
        vel = np.where(dist > 0, to_go / np.maximum(dist, 1e-12) * speed, 0.0)
        shown = here.copy()
        for i, w in free.items():
            pos[i] = [np.interp(t, w[:, 0], w[:, 1]), np.interp(t, w[:, 0], w[:, 2])]
            vel[i] = (np.array([np.interp(t + step_s, w[:, 0], w[:, 1]),
                                np.interp(t + step_s, w[:, 0], w[:, 2])]) - pos[i]) / step_s
            shown[i] = True
        yield ({r: tuple(p) for r, p, h in zip(ids, pos.tolist(), shown, strict=True) if h},
               {r: tuple(v) for r, v, h in zip(ids, vel.tolist(), shown, strict=True) if h})
        step = np.minimum(speed * step_s, dist)
        pos += np.where(dist > 0, to_go / np.maximum(dist, 1e-12), 0.0) * step
        here &= np.linalg.norm(dst - pos, axis=1) > 1e-9
        t += step_s


#: The full computation over all n² pairs at every step is most of this test's time: above
#: this many robots a scenario's replay takes minutes (scenario7-500: 3.3 to 5 min whole), so
#: it is slow, and only its first SLOW_STEPS steps are compared (CI time).
SLOW_ROBOTS = 300
SLOW_STEPS = 150


def _shipped_robots(name: str) -> int:
    text = (SCENARIOS / name / "scenario.yaml").read_text()
    for line in text.splitlines():
        if line.strip().startswith("robots:") and line.split(":", 1)[1].strip().isdigit():
            return int(line.split(":", 1)[1])
    return 0


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.slow) if _shipped_robots(n) > SLOW_ROBOTS else n
    for n in SHIPPED])
def test_quantised_delta_q_in_reach_is_the_full_computations_at_every_step(name: str) -> None:
    exp = load_experiment(SCENARIOS / name / "scenario.yaml", SCENARIOS / name / "experiment.rune")
    scenario = exp.scenario
    robots = [s.name for s in exp.definition.robots]
    conduits = {r: exp.definition.peers(r) for r in robots}
    table = DeltaQTable(wlan_model(scenario, robots), robots, conduits,
                        np.random.default_rng(scenario.seed))
    index = {r: i for i, r in enumerate(robots)}
    conduit = np.zeros((len(robots), len(robots)), dtype=bool)
    for src, dsts in conduits.items():
        conduit[index[src], [index[d] for d in dsts if d in index]] = True
    full = wlan_model(scenario, robots)
    full_rng = np.random.default_rng(scenario.seed)
    steps = linked_seen = 0
    for positions, velocities in trajectory(scenario, scenario.step_ms / 1000.0):
        matrix = table.step(positions, velocities)
        # the full computation, as the master made it before the pairs in reach: every pair
        pos = np.array([positions.get(r, (np.nan, np.nan)) for r in robots], dtype=float)
        pos[np.isnan(pos).any(axis=1)] = 1e9
        vel = np.array([velocities.get(r, (0.0, 0.0)) for r in robots], dtype=float)
        q = full.step(pos, vel, full_rng)
        linked = connected(q) & conduit
        want = quantise_arrays(q.loss, q.delay_ms, q.jitter_ms, q.bandwidth_bps, linked)
        got = quantise_step(matrix)
        assert np.array_equal(got, want), f"{name}: quantised ΔQ differs at step {steps}"
        assert np.array_equal(matrix.linked, linked)
        assert np.array_equal(matrix.links, np.flatnonzero(linked))
        for field in ("loss", "delay_ms", "jitter_ms", "bandwidth_bps"):
            assert np.array_equal(getattr(matrix, field)[linked], getattr(q, field)[linked])
        linked_seen += int(linked.sum())
        steps += 1
        if len(robots) > SLOW_ROBOTS and steps == SLOW_STEPS:
            break
    assert steps > 10
    if len(robots) > 1:
        assert linked_seen > 0, "the replay must have links to compare"


def test_faults_stack_field_by_field_the_later_one_winning() -> None:
    """Overlapping faults, merged as arrays, give each held pair what merging them one pair at
    a time in the order they were set gives; a fault never brings a pair out of reach in."""
    from channel import Environment, Radio, WlanModel

    rng = np.random.default_rng(11)
    names = [f"rb{i}" for i in range(7)]
    model = WlanModel([Radio(pt_dbm=15.0)] * 7, Environment(alpha=3.0))
    table = DeltaQTable(model, names, {r: names for r in names}, rng)
    positions = {r: (float(x), 0.0) for r, x in zip(names, [0, 5, 10, 15, 20, 400, 800],
                                                     strict=True)}
    table.update(positions, {})
    plain = table.snapshot()
    faults = []
    for fid in range(5):
        pairs = {}
        for _ in range(12):
            a, b = rng.choice(7, 2, replace=False)
            chosen = rng.choice(["loss", "delay_ms", "jitter_ms", "bandwidth_bps"],
                                int(rng.integers(1, 3)), replace=False)
            pairs[(names[a], names[b])] = {f: float(rng.choice([0.0, 0.3, 1.0, 7.5]))
                                           for f in chosen}
        table.set_fault(str(fid), pairs)
        faults.append(pairs)
    matrix = table.snapshot()
    checked = 0
    for a in names:
        for b in names:
            if a == b:
                continue
            held: dict[str, float] = {}
            for pairs in faults:  # one pair at a time, in order: what the faults mean
                held |= pairs.get((a, b), {})
            i, j = names.index(a), names.index(b)
            if not plain.linked[i, j]:
                assert not matrix.linked[i, j]
                continue
            want = {f: float(getattr(plain, f)[i, j]) for f in
                    ("loss", "delay_ms", "jitter_ms", "bandwidth_bps")} | held
            got = {f: float(getattr(matrix, f)[i, j]) for f in want}
            assert got == want, (a, b)
            assert matrix.linked[i, j] == (want["loss"] < 1.0 and want["bandwidth_bps"] > 0.0)
            dq = table.delta_q(a, b)  # the per-pair path agrees with the matrix
            assert dq.cut == (not matrix.linked[i, j])
            if matrix.linked[i, j]:
                assert (dq.loss, dq.delay_ms, dq.jitter_ms, dq.bandwidth_bps) == tuple(
                    want[f] for f in ("loss", "delay_ms", "jitter_ms", "bandwidth_bps"))
            checked += bool(held)
    assert checked > 10


def test_an_override_links_a_pair_out_of_reach_until_its_robot_is_out_of_the_run() -> None:
    from channel import Environment, Radio, WlanModel
    from channel.deltaq import DeltaQ

    names = ["a", "b", "c"]
    model = WlanModel([Radio(pt_dbm=15.0)] * 3, Environment(alpha=3.0))
    table = DeltaQTable(model, names, {r: names for r in names}, np.random.default_rng(1))
    far = {"a": (0.0, 0.0), "b": (5.0, 0.0), "c": (5000.0, 0.0)}
    table.update(far, {})
    assert table.quality is not None and table.quality.find(0, 2) is None  # out of reach
    table.set_override("a", "c", DeltaQ(0.1, 20.0, 2.0, 5e5))
    matrix = table.snapshot()
    assert matrix.linked[0, 2] and 2 in matrix.links.tolist()
    assert (matrix.loss[0, 2], matrix.delay_ms[0, 2], matrix.bandwidth_bps[0, 2]) == \
        (0.1, 20.0, 5e5)
    assert ("a", "c") in matrix.connected_pairs() and ("c", "a") not in matrix.connected_pairs()
    assert np.array_equal(matrix.links, np.flatnonzero(matrix.linked))
    table.silence(["c"])
    cut = table.snapshot()
    assert not cut.linked[0, 2] and cut.loss[0, 2] == 1.0 and cut.linked[0, 1]
    assert np.array_equal(cut.links, np.flatnonzero(cut.linked))
