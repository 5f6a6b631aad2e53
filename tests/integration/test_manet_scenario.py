"""The routing scenario end to end (``scenarios/manet-babel``): Babel over the per-receiver
medium, with real containers, real babeld and real probes.

What must hold (issue: a real MANET): routes over relays appear (probes that took more than
one hop), and the watched flows deliver between robots that have no direct link (rb01 and
rb05 start 44 m apart, where indoor's range is about 18 m); the thesis' own parts still work
(every robot arrives, nothing collides). Real time: about a minute.
"""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import pytest

from rune_master.run_command import run_scenario

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow]

#: Beyond any link of indoor's model here (range about 18.3 m, shadowing σ 2 dB).
NO_DIRECT_LINK_M = 30.0


def test_babel_routes_over_relays_and_delivers_beyond_radio_range(
        repo_root, tmp_path, monkeypatch, docker_client, robot_image, root_user) -> None:
    monkeypatch.chdir(repo_root)
    code = asyncio.run(run_scenario(Path("scenarios/manet-babel"), None, None, tmp_path,
                                    port=0))
    (folder,) = tmp_path.glob("manet-babel-*")
    summary = json.loads((folder / "summary.json").read_text())
    assert code == 0, summary["why"]
    assert summary["collisions"] == 0 and summary["arrived"] == 5
    assert (folder / "flows.png").exists()
    run = json.loads((folder / "run.json").read_text())
    assert run["shaper_backend"] == "medium"
    logs = next((folder / "logs").iterdir())
    steps = {robot: {e["step"]: e for e in map(json.loads, (logs / robot / f"{robot}.jsonl")
                                                .read_text().splitlines())
                     if e.get("event") == "step"}
             for robot in ("rb01", "rb05")}
    for name, (src, dst) in {"rb05>rb01": ("rb05", "rb01"),
                             "rb01>rb05": ("rb01", "rb05")}.items():
        flow = summary["flows"][name]
        print(f"\n{name}: {flow}")
        assert flow["relayed"] > 0, f"{name}: no probe took a relayed route"
        far = []  # probes delivered while the two were out of each other's range
        for e in steps[dst].values():
            for flow_name, sent_at, _, hops in e.get("flow_received") or []:
                a, b = steps[src].get(sent_at), steps[dst].get(sent_at)
                if flow_name == name and a and b and math.dist(a["position"],
                                                               b["position"]) > NO_DIRECT_LINK_M:
                    far.append(hops)
        assert far and min(far) > 1, f"{name}: {len(far)} probes delivered beyond range"
