"""Pure parts of the netem VM harness: asset file parsing, kept paths, the QEMU command line.

No VM is booted here (that is tests/integration/test_vm_netem_smoke.py); these run anywhere.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import netemvm


def write_assets(tmp_path: Path) -> Path:
    for name in ("vmlinux", "initrd.cpio"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "modules").mkdir()
    (tmp_path / "current.env").write_text(
        f"NETEMVM_KERNEL={tmp_path / 'vmlinux'}\nNETEMVM_INITRD={tmp_path / 'initrd.cpio'}\n"
        f"NETEMVM_MODDIR={tmp_path / 'modules'}\nNETEMVM_KERNEL_VERSION=6.1.0-test\n")
    return tmp_path


def test_assets_load_reads_current_env(tmp_path: Path) -> None:
    assets = netemvm.VmAssets.load(write_assets(tmp_path))
    assert assets.version == "6.1.0-test"
    assert assets.kernel == tmp_path / "vmlinux"


def test_assets_load_names_missing_file_and_bad_line(tmp_path: Path) -> None:
    with pytest.raises(netemvm.VmError, match=r"build\.sh"):
        netemvm.VmAssets.load(tmp_path)
    write_assets(tmp_path)
    (tmp_path / "vmlinux").unlink()
    with pytest.raises(netemvm.VmError, match="vmlinux, which does not exist"):
        netemvm.VmAssets.load(tmp_path)
    (tmp_path / "current.env").write_text("NETEMVM_KERNEL=/x\nno equals sign\n")
    with pytest.raises(netemvm.VmError, match=r"current.env:2: expected KEY=VALUE"):
        netemvm.VmAssets.load(tmp_path)


def test_vm_available_gives_the_reason(tmp_path: Path) -> None:
    reason = netemvm.vm_available(tmp_path)
    assert reason is not None and ("build.sh" in reason)


def test_kept_paths_keeps_outermost_private_dirs_only(tmp_path: Path) -> None:
    script = tmp_path / "sub" / "probe.py"
    script.parent.mkdir()
    script.write_text("")
    kept = netemvm.kept_paths([tmp_path, script, Path("/work/main"), Path("/tmp"),
                               Path(netemvm.JOB_DIR_IN_VM) / "script.py"])
    expected = [str(tmp_path)] if str(tmp_path).startswith(netemvm.VM_PRIVATE_DIRS) else []
    assert kept == expected
    with pytest.raises(ValueError, match="no spaces"):
        netemvm.kept_paths([Path("/tmp/a b")])


def test_qemu_command_per_clock(tmp_path: Path) -> None:
    assets = netemvm.VmAssets.load(write_assets(tmp_path))
    job = tmp_path / "job"

    def command(clock: netemvm.Clock) -> list[str]:
        return netemvm.qemu_command(assets, job, clock=clock, modules=("sch_netem", "veth"),
                                    smp=2, memory_mb=512, keep=["/tmp/ci"])

    icount, realtime = command("icount"), command("realtime")
    append = icount[icount.index("-append") + 1]
    assert "netemvm.modules=sch_netem,veth" in append and "netemvm.keep=/tmp/ci" in append
    assert "noapictimer" in append
    assert icount[icount.index("-icount") + 1] == "shift=0,sleep=off"
    assert icount[icount.index("-smp") + 1] == "1"  # icount runs one vCPU
    assert "-icount" not in realtime and realtime[realtime.index("-smp") + 1] == "2"
    assert f"local,id=job,path={job},security_model=none" in realtime


def test_run_in_vm_rejects_unknown_clock(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="clock must be"):
        netemvm.run_in_vm("pass", clock="wallclock", cache_dir=tmp_path)  # type: ignore[arg-type]
