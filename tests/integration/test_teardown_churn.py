"""Teardown churn: many bring-ups and teardowns in a row leave no network stuck.

Docker Engine 20.10 has been seen to keep a network it cannot remove ("has active endpoints",
with no container attached: its stored endpoint count drifted, moby/moby#42119) after a
teardown. Each cycle here brings an experiment up through the real master (containers, both
networks, conduits, shaper), lets it step, deletes it, and counts what teardown left: the
count must be zero, for 30 cycles of a 2-robot experiment and 5 of scenario 4 (50 robots).
``make bench-churn`` runs the same loop and prints the counts.
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import pytest
from leftovers import assert_nothing_left

from rune_master.control.api_models import ExperimentCreate
from rune_master.control.inputs import InputFolders
from rune_master.control.testbed import Testbed
from rune_master.site.containers import DockerRuntime

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow,
              pytest.mark.usefixtures("robot_image", "root_user")]

REPO = Path(__file__).resolve().parents[2]


async def churn(testbed: Testbed, scenario: str, cycles: int, steps: int = 1) -> dict:
    """``cycles`` times: create, start, step until ``steps``, delete; what was left each time."""
    folder = REPO / "scenarios" / scenario
    body = ExperimentCreate(scenario=str(folder / "scenario.yaml"),
                            definition=str(folder / "experiment.rune"), mode="realtime")
    stuck, cycle_s = [], []
    for _ in range(cycles):
        t0 = time.monotonic()
        run = testbed.create(body)
        testbed.start(run.id)
        while not run.over and (run.engine is None or run.engine.status.step < steps):
            await asyncio.sleep(0.1)
        assert run.state in ("running", "paused"), f"{run.id}: {run.state}: {run.why}"
        await testbed.delete(run.id)
        stuck += [x.as_json() for x in run.leftovers]
        cycle_s.append(time.monotonic() - t0)
    return {"scenario": scenario, "cycles": cycles, "stuck": len(stuck), "left": stuck,
            "cycle_s_max": round(max(cycle_s), 1), "total_s": round(sum(cycle_s), 1)}


@pytest.mark.parametrize(("scenario", "cycles"), [("scenario2", 30), ("scenario4", 5)])
def test_repeated_bringup_and_teardown_leaves_no_network_stuck(scenario, cycles, docker_client,
                                                                image_tag, tmp_path):
    testbed = Testbed(DockerRuntime(docker_client), image_tag, tmp_path, tmp_path / "compose",
                      write_summary=False, inputs=InputFolders.of([REPO / "scenarios"]))
    result = asyncio.run(churn(testbed, scenario, cycles))
    print(f"\nchurn: {json.dumps(result)}")
    assert result["stuck"] == 0, result["left"]
    assert_nothing_left(docker_client)
