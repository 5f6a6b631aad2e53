"""Reading the host's and the containers' memory from /proc and the cgroup files."""

from __future__ import annotations

from rune_master.run.memory import containers_rss_mb, host_used_mb


def test_host_used_is_total_minus_available(tmp_path) -> None:
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       2048000 kB\nMemFree:  10 kB\n"
                       "MemAvailable:   1024000 kB\nCached: 5 kB\n")
    assert host_used_mb(meminfo) == 1000.0


def test_containers_rss_from_cgroup_v1_or_v2_and_none_without(tmp_path) -> None:
    v1, v2 = tmp_path / "v1.stat", tmp_path / "v2.stat"
    v1.write_text("cache 4096\nrss 1048576\ntotal_cache 8192\ntotal_rss 3145728\n")
    v2.write_text("anon 2097152\nfile 4096\n")
    assert containers_rss_mb((tmp_path / "missing", v1)) == 3.0
    assert containers_rss_mb((v2,)) == 2.0
    assert containers_rss_mb((tmp_path / "missing",)) is None
