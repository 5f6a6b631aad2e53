"""The containers' counters (rune_master.site.usage) read from a cgroup tree laid out as the
kernel's (v1 as on these machines, v2 as on newer hosts); the real ones are read in
tests/integration/test_scenarios_e2e.py."""

from __future__ import annotations

from pathlib import Path

from rune_master.results.summary import usage_summary
from rune_master.site.usage import SpacesUsage, usage_of

V1 = "\n".join(f"{i}:{c}:/docker/abc" for i, c in enumerate(
    ("cpu", "cpuacct", "memory", "pids", "name=systemd"), start=1)) + "\n0::/docker/abc\n"


def v1_tree(tmp: Path, cpu_ns: int, rss: int) -> tuple[Path, Path]:
    proc, root = tmp / "proc", tmp / "cgroup"
    (proc / "42").mkdir(parents=True, exist_ok=True)
    (proc / "42" / "cgroup").write_text(V1)
    for c in ("cpuacct", "memory"):
        (root / c / "docker" / "abc").mkdir(parents=True, exist_ok=True)
    (root / "cpuacct/docker/abc/cpuacct.usage").write_text(f"{cpu_ns}\n")
    (root / "memory/docker/abc/memory.stat").write_text(
        f"cache 100\nrss {rss}\ntotal_cache 100\ntotal_rss {rss}\n")
    return proc, root


def test_cgroup_v1_counters(tmp_path):
    proc, root = v1_tree(tmp_path, 2_500_000_000, 40 * 2**20)
    u = usage_of(42, proc, root)
    assert u is not None and u.cpu_s == 2.5 and u.rss_mib == 40.0


def test_cgroup_v2_counters(tmp_path):
    proc, root = tmp_path / "proc", tmp_path / "cgroup"
    (proc / "7").mkdir(parents=True)
    (proc / "7" / "cgroup").write_text("0::/system.slice/docker-abc.scope\n")
    unified = root / "system.slice" / "docker-abc.scope"
    unified.mkdir(parents=True)
    (unified / "cpu.stat").write_text("usage_usec 1500000\nuser_usec 1000000\n")
    (unified / "memory.stat").write_text("anon 10485760\nfile 4096\n")
    u = usage_of(7, proc, root)
    assert u is not None and u.cpu_s == 1.5 and u.rss_mib == 10.0


def test_a_process_gone_has_no_counters(tmp_path):
    assert usage_of(99, tmp_path, tmp_path) is None


def test_cpu_over_the_stepping_and_memory_at_its_end(tmp_path):
    proc, root = v1_tree(tmp_path, 1_000_000_000, 30 * 2**20)
    usage = SpacesUsage({"rb01": 42, "gone": 99}, proc, root)
    usage.start()
    v1_tree(tmp_path, 1_300_000_000, 35 * 2**20)  # 0.3 s of CPU over the steps
    result = usage.stop(steps=100)
    assert result == {"steps": 100, "spaces": {
        "rb01": {"cpu_s": 0.3, "cpu_ms_per_step": 3.0, "rss_mib": 35.0}}}
    assert usage.stop(steps=200) is result, "the run ends once"
    s = usage_summary(result, {"rb01"})
    assert s["robot_cpu_ms_per_step"] == 3.0 and s["mem_mib_per_robot"] == 35.0


def test_no_stepping_no_usage(tmp_path):
    proc, root = v1_tree(tmp_path, 1, 1)
    assert SpacesUsage({"rb01": 42}, proc, root).stop(steps=10) is None
    assert usage_summary(None, set()) is None
