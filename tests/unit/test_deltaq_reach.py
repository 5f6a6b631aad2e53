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
    that has arrived is gone from the report (it left the field)."""
    ids = list(scenario.robot_ids)
    pos = np.array([r.source for r in scenario.robots], dtype=float)
    dst = np.array([r.destination for r in scenario.robots], dtype=float)
    speed = np.array([r.max_velocity for r in scenario.robots], dtype=float)[:, None]
    here = np.ones(len(ids), dtype=bool)
    while here.any():
        to_go = dst - pos
        dist = np.linalg.norm(to_go, axis=1, keepdims=True)
        vel = np.where(dist > 0, to_go / np.maximum(dist, 1e-12) * speed, 0.0)
        yield ({r: tuple(p) for r, p, h in zip(ids, pos.tolist(), here, strict=True) if h},
               {r: tuple(v) for r, v, h in zip(ids, vel.tolist(), here, strict=True) if h})
        step = np.minimum(speed * step_s, dist)
        pos += np.where(dist > 0, to_go / np.maximum(dist, 1e-12), 0.0) * step
        here &= np.linalg.norm(dst - pos, axis=1) > 1e-9


@pytest.mark.parametrize("name", SHIPPED)
def test_quantised_delta_q_in_reach_is_the_full_computations_at_every_step(name: str) -> None:
    exp = load_experiment(SCENARIOS / name / "scenario.yaml", SCENARIOS / name / "experiment.rune")
    scenario = exp.scenario
    robots = [s.name for s in exp.definition.robots]
    conduits = {r: exp.definition.peers(r) for r in robots}
    table = DeltaQTable(wlan_model(scenario, robots), robots, conduits,
                        np.random.default_rng(scenario.seed))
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
        linked = connected(q) & table._conduit
        want = quantise_arrays(q.loss, q.delay_ms, q.jitter_ms, q.bandwidth_bps, linked)
        got = quantise_step(matrix)
        assert np.array_equal(got, want), f"{name}: quantised ΔQ differs at step {steps}"
        assert np.array_equal(matrix.linked, linked)
        assert np.array_equal(matrix.links, np.flatnonzero(linked))
        for field in ("loss", "delay_ms", "jitter_ms", "bandwidth_bps"):
            assert np.array_equal(getattr(matrix, field)[linked], getattr(q, field)[linked])
        linked_seen += int(linked.sum())
        steps += 1
    assert steps > 10
    if len(robots) > 1:
        assert linked_seen > 0, "the replay must have links to compare"
