"""``rune export DIR --mcap``: a synthetic results folder (three robots driving straight, a moving
disc, a turned box, a polygon wall, a fault applied and healed, two plans) as MCAP, read back
with the ``mcap`` reader; and the partial and broken folders it must still write, or refuse."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
from foxglove_support import STEPS, read_mcap, write_foxglove_run
from view_support import THREE, scenario_of

from rune_master.cli import main
from rune_master.results.plans import PLANS_FILE, PlanLog
from rune_master.view.foxglove import messages as fm
from rune_master.view.foxglove.export import MCAP_FILE, ExportError, export_mcap
from runespace.motion import ObstacleMotion


def _robot_positions(folder: Path, robot: str) -> dict[int, list[float]]:
    log = folder / "logs" / "eview0001" / robot / f"{robot}.jsonl"
    return {d["step"]: d["position"] for d in map(json.loads, log.read_text().splitlines())
            if d["event"] == "step"}


def test_a_run_reads_back_with_one_scene_per_step_at_the_logged_positions(tmp_path) -> None:
    folder = write_foxglove_run(tmp_path)
    done = export_mcap(folder)
    assert done.path == folder / MCAP_FILE and done.steps == STEPS and done.robots == 3
    rec = read_mcap(done.path)
    scenes = rec.topic("/scene")
    assert len(scenes) == STEPS
    step_s = scenario_of(THREE).step_s
    assert [t for t, _ in scenes] == [fm.ns(k * step_s) for k in range(STEPS)]
    for robot in ("rb01", "rb02", "rb03"):
        logged = _robot_positions(folder, robot)
        for k, (_, scene) in enumerate(scenes):
            (entity,) = [e for e in scene["entities"] if e["id"] == f"robot/{robot}"]
            p = entity["cylinders"][0]["pose"]["position"]
            assert [p["x"], p["y"]] == logged[k]
            assert entity["texts"][0]["text"] == robot
    # log_time never goes back, over the whole file
    times = [t for _, _, t, _ in rec.messages]
    assert times == sorted(times)
    assert len(rec.topic("/timing")) == STEPS and len(rec.topic("/deltaq")) == STEPS
    assert [m["overrun"] for _, m in rec.topic("/timing")].count(True) == 1


def test_obstacles_are_to_scale_and_the_moving_one_moves(tmp_path) -> None:
    folder = write_foxglove_run(tmp_path)
    rec = read_mcap(export_mcap(folder).path)
    scenario = scenario_of(THREE)
    motion = ObstacleMotion.of(next(o for o in scenario.obstacles if o.id == "disc"))
    seen = []
    for t, scene in rec.topic("/scene"):
        ents = {e["id"]: e for e in scene["entities"]}
        disc = ents["obstacle/disc"]["cylinders"][0]
        assert disc["size"]["x"] == pytest.approx(2.0)  # radius 1 m
        x, y = motion.position_at(t / 1e9)
        assert (disc["pose"]["position"]["x"], disc["pose"]["position"]["y"]) == \
            pytest.approx((x, y))
        seen.append(disc["pose"]["position"]["x"])
        box = ents["obstacle/desk"]["cubes"][0]
        assert (box["size"]["x"], box["size"]["y"]) == (2.0, 1.0)
        q = box["pose"]["orientation"]
        assert 2 * math.degrees(math.atan2(q["z"], q["w"])) == pytest.approx(30.0)
        wall = ents["obstacle/wall"]["lines"][0]
        assert wall["type"] == fm.LINE_LOOP
        assert [(p["x"], p["y"]) for p in wall["points"]] == [(-5, -5), (-4, -5), (-4, 15),
                                                              (-5, 15)]
    assert seen[-1] > seen[0]  # it moved


def test_links_faults_plans_logs_and_metadata(tmp_path) -> None:
    folder = write_foxglove_run(tmp_path)
    rec = read_mcap(export_mcap(folder).path)
    step_s = scenario_of(THREE).step_s
    links = [next(e for e in m["entities"] if e["id"] == "links") for _, m in rec.topic("/scene")]
    # rb01 and rb02 are 5 m apart indoors: linked before the isolation, cut during it
    def pairs(entity: dict) -> int:
        return len(entity["lines"][0]["points"]) // 2 if entity["lines"] else 0
    assert pairs(links[2]) >= 1
    assert pairs(links[5]) < pairs(links[2])
    faults = rec.topic("/faults")
    assert [(t, m["message"].split(":")[0]) for t, m in faults] == [
        (fm.ns(4 * step_s), "fault f1 applied"), (fm.ns(8 * step_s), "fault f1 healed")]
    assert faults[0][1]["level"] == fm.WARNING
    (t1, p1), = rec.topic("/plans/rb01")
    (t3, p3), = rec.topic("/plans/rb03")
    assert t1 == 0 and len(p1["poses"]) == 2
    assert t3 == fm.ns(1.25) and [p["position"]["x"] for p in p3["poses"]] == [5.0, 6.0, 30.0]
    logs = rec.topic("/log")
    hardware = [(t, m) for t, m in logs if m["name"] == "rb01" and
                m["message"].startswith("hardware")]
    assert [t for t, _ in hardware] == [fm.ns(1.5)]
    assert hardware[0][1]["file"].endswith("rb01/rb01.jsonl") and hardware[0][1]["line"] > 1
    assert any(m["name"] == "map_manager" and m["message"].startswith("arrival")
               for _, m in logs) is False  # 12 steps: nobody arrived yet
    assert not any(m["message"].startswith("step") for _, m in logs)  # drawn, not logged
    meta = rec.metadata["run"]
    assert meta["scenario"] == "three" and meta["experiment"] == "eview0001"
    assert meta["seed"] == str(scenario_of(THREE).seed) and meta["step_s"] == str(step_s)


def test_a_run_that_failed_at_step_5_exports_what_exists_with_warnings(tmp_path) -> None:
    folder = write_foxglove_run(tmp_path)
    logs = folder / "logs" / "eview0001"
    master = logs / "master.jsonl"
    lines = master.read_text().splitlines(keepends=True)
    cut = next(i for i, line in enumerate(lines) if '"step": 5,' in line)
    master.write_text("".join(lines[:cut]) + lines[cut][:40])  # the run died mid-write
    shutil.rmtree(logs / "rb02")
    (folder / PLANS_FILE).unlink()
    warned: list[str] = []
    done = export_mcap(folder, tmp_path / "out.mcap", warn=warned.append)
    assert done.steps == 5 and done.warnings == warned
    assert any("rb02" in w and "no log" in w for w in warned)
    assert any(PLANS_FILE in w and "missing" in w for w in warned)
    rec = read_mcap(tmp_path / "out.mcap")
    assert len(rec.topic("/scene")) == 5
    rb02 = [next(e for e in m["entities"] if e["id"] == "robot/rb02")
            for _, m in rec.topic("/scene")]
    source = scenario_of(THREE).robot("rb02").source
    assert {(e["cylinders"][0]["pose"]["position"]["x"],
             e["cylinders"][0]["pose"]["position"]["y"]) for e in rb02} == {tuple(source)}


def test_a_bad_line_ends_the_steps_there_and_says_where(tmp_path) -> None:
    folder = write_foxglove_run(tmp_path)
    log = folder / "logs" / "eview0001" / "rb03" / "rb03.jsonl"
    lines = log.read_text().splitlines(keepends=True)
    lines[4] = '{"event": "step", "step": 3, "position": [NaN, 1]}\n'  # line 5
    log.write_text("".join(lines))
    warned: list[str] = []
    done = export_mcap(folder, warn=warned.append)
    assert done.steps < STEPS
    assert any("rb03/rb03.jsonl:5" in w for w in warned), warned
    rec = read_mcap(done.path)
    assert len(rec.topic("/scene")) == done.steps
    assert len(rec.topic("/faults")) == 2  # the other streams are whole


def test_a_folder_with_nothing_to_draw_is_an_error_naming_the_file(tmp_path, capsys) -> None:
    folder = write_foxglove_run(tmp_path)
    (folder / "scenario.json").unlink()
    with pytest.raises(ExportError, match=r"scenario\.json: missing"):
        export_mcap(folder)
    assert not (folder / MCAP_FILE).exists()
    assert main(["export", str(folder), "--mcap"]) == 1
    assert "scenario.json: missing" in capsys.readouterr().err
    assert list(folder.glob("*.mcap*")) == [] and list(folder.glob(".*.part")) == []


def test_the_cli_writes_into_the_folder_or_to_out_and_warns_on_stderr(tmp_path, capsys) -> None:
    folder = write_foxglove_run(tmp_path)
    assert main(["export", str(folder), "--mcap"]) == 0
    out = capsys.readouterr()
    assert f"wrote {folder / MCAP_FILE}: {STEPS} steps, 3 robots" in out.out
    (folder / PLANS_FILE).unlink()
    assert main(["export", str(folder), "--mcap", str(tmp_path / "x.mcap")]) == 0
    out = capsys.readouterr()
    assert "rune export: warning:" in out.err and PLANS_FILE in out.err
    assert len(read_mcap(tmp_path / "x.mcap").topic("/scene")) == STEPS


def test_a_symbolic_link_in_the_folder_is_refused_not_followed(tmp_path) -> None:
    folder = write_foxglove_run(tmp_path)
    secret = tmp_path / "secret.jsonl"
    secret.write_text('{"event": "hardware", "t": 0.5, "what": "SECRET"}\n')
    log = folder / "logs" / "eview0001" / "map_manager" / "map_manager.jsonl"
    log.unlink()
    log.symlink_to(secret)
    with pytest.raises(ExportError, match="symbolic link"):
        export_mcap(folder)


def test_a_packet_capture_in_the_folder_is_attached(tmp_path) -> None:
    folder = write_foxglove_run(tmp_path)
    (folder / "wlan.pcapng").write_bytes(b"\x0a\x0d\x0d\x0a" + bytes(28))
    (folder / "logs" / "eview0001" / "rb01" / "rb01.pcapng").write_bytes(b"\x0a\x0d\x0d\x0a")
    rec = read_mcap(export_mcap(folder).path)
    assert sorted(rec.attachments) == ["logs/eview0001/rb01/rb01.pcapng", "wlan.pcapng"]


def test_the_plan_log_never_raises_into_the_step(tmp_path) -> None:
    log = PlanLog(tmp_path / "file-not-folder" / PLANS_FILE)
    (tmp_path / "file-not-folder").write_text("")  # its folder cannot be made
    log.write(1, 0.25, {"rb01": [[0.0, 1.0, 2.0]]})
    assert log.error is not None and "file-not-folder" in log.error
    ok = PlanLog(tmp_path / PLANS_FILE)
    ok.write(1, 0.25, {"rb01": [[0.0, float("nan"), 2.0]]})  # not a plan to draw
    ok.write(2, 0.5, {})
    ok.write(3, 0.75, {"rb01": [[0.75, 1.0, 2.0]]})
    ok.close()
    assert ok.skipped == 1 and ok.error is None
    assert [json.loads(line)["step"] for line in (tmp_path / PLANS_FILE).read_text().splitlines()
            ] == [3]


def test_a_write_that_fails_leaves_no_file_behind(tmp_path, monkeypatch) -> None:
    folder = write_foxglove_run(tmp_path)
    export_mcap(folder)  # an earlier export stays as it was
    before = (folder / MCAP_FILE).read_bytes()

    def disk_full(self) -> None:  # the disk is the edge: it fills up at the end
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("mcap.writer.Writer.finish", disk_full)
    with pytest.raises(OSError, match="No space"):
        export_mcap(folder)
    assert (folder / MCAP_FILE).read_bytes() == before
    assert not [p.name for p in folder.iterdir() if p.name.endswith(".part")]
