"""Run Python code as root inside a throwaway QEMU VM whose kernel has sch_netem.

Why: the machines this project is built and tested on run a kernel without ``sch_netem``, so the
netem shaper backend cannot be tested against their kernel. Debian's stock amd64 kernel has
netem (and HTB, u32, veth, ifb, … as modules); ``tests/vm/build.sh`` fetches it and packs a
busybox initramfs. :func:`run_in_vm` boots that kernel under QEMU's TCG (no KVM here), with the
host's root filesystem shared read-only over virtio-9p, so the host's interpreter, virtualenv and
repository run unchanged at the same paths. The VM has private, writable ``/tmp``, ``/run``
(with ``/run/netns``), ``/var/tmp``, ``/dev``, ``/proc`` and ``/sys``; everything else is the
host's, read-only. The script's stdout, stderr and exit status come back through a second,
writable 9p share (the per-run job directory); the serial console is kept for diagnostics.

Two clocks (``clock=``):

* ``"realtime"``: the guest clock follows the host's. Delays measured in the guest include
  the emulator's scheduling noise, which grows with the host's load.
* ``"icount"``: the guest clock is virtual, advanced per emulated instruction, and skips
  ahead while the guest idles (``-icount shift=0,sleep=off``). Timings seen in the guest are
  then those of a fast, unloaded machine whatever the host's load: the right clock for checking
  that configured qdiscs produce the configured ΔQ. It runs one vCPU.

``icount`` is the default: on these shared 2-core machines realtime RTTs for a 20 ms netem
delay ranged from 21 to 370 ms with the host's load, and an emulated UDP sender reached only
1.5–6.4 of an 8 Mbit/s HTB rate; icount gave 20.05 ms and 7.677 Mbit/s (of 7.678 expected) in
every run. Its catch: during file I/O the guest's clock races ahead (``import numpy`` reads
as ~68 s on it), so time only sections without file I/O and put no guest-side timeouts
around imports or ``subprocess``.

Typical use in a test (``tests/`` is not a package, so put this directory on ``sys.path``)::

    sys.path.insert(0, str(REPO / "tests" / "vm"))
    import netemvm
    reason = netemvm.vm_available()
    if reason:
        pytest.fail(reason)  # in CI; elsewhere pytest.skip(reason)
    result = netemvm.run_in_vm("import os; print(os.uname().release)", timeout_s=180)
    assert result.returncode == 0, result.stderr
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CACHE = REPO_ROOT / ".cache" / "vm"
QEMU = "qemu-system-x86_64"
BUILD_HINT = "run `bash tests/vm/build.sh` (as root; installs qemu-system-x86, fetches a kernel)"

#: Modules loaded before the script runs; others still load on demand (request_module).
DEFAULT_MODULES: tuple[str, ...] = (
    "sch_netem", "sch_htb", "sch_tbf", "sch_ingress", "cls_u32", "cls_matchall",
    "act_mirred", "veth", "ifb",
)
#: Places with a fresh tmpfs in the guest; host paths under them are hidden unless kept.
VM_PRIVATE_DIRS: tuple[str, ...] = ("/tmp", "/run", "/var/tmp")
JOB_DIR_IN_VM = "/tmp/netemvm-job"

Clock = Literal["realtime", "icount"]


class VmError(RuntimeError):
    """The VM itself failed (no assets, timeout, crash): not the script's own failure."""


@dataclass(frozen=True)
class VmAssets:
    """Kernel, initramfs and module tree produced by ``tests/vm/build.sh``."""

    kernel: Path
    initrd: Path
    moddir: Path
    version: str

    @classmethod
    def load(cls, cache_dir: Path = DEFAULT_CACHE) -> VmAssets:
        """Read ``current.env`` in ``cache_dir``; raise VmError naming what is missing."""
        env_file = cache_dir / "current.env"
        if not env_file.is_file():
            raise VmError(f"{env_file} does not exist: {BUILD_HINT}")
        values: dict[str, str] = {}
        for lineno, line in enumerate(env_file.read_text().splitlines(), start=1):
            key, sep, value = line.partition("=")
            if not sep:
                raise VmError(f"{env_file}:{lineno}: expected KEY=VALUE, got {line!r}")
            values[key] = value
        try:
            assets = cls(
                kernel=Path(values["NETEMVM_KERNEL"]),
                initrd=Path(values["NETEMVM_INITRD"]),
                moddir=Path(values["NETEMVM_MODDIR"]),
                version=values["NETEMVM_KERNEL_VERSION"],
            )
        except KeyError as missing:
            raise VmError(f"{env_file}: no {missing.args[0]}: {BUILD_HINT}") from None
        for path in (assets.kernel, assets.initrd, assets.moddir):
            if not path.exists():
                raise VmError(f"{env_file} names {path}, which does not exist: {BUILD_HINT}")
        return assets


@dataclass(frozen=True)
class VmResult:
    """What the script left: its exit status and output, plus the VM's serial console."""

    returncode: int
    stdout: str
    stderr: str
    console: str
    wall_s: float


def vm_available(cache_dir: Path = DEFAULT_CACHE) -> str | None:
    """None when :func:`run_in_vm` can run here, else the reason it cannot."""
    if sys.platform != "linux":
        return f"the netem VM needs Linux, not {sys.platform}"
    if shutil.which(QEMU) is None:
        return f"{QEMU} is not installed: {BUILD_HINT}"
    try:
        VmAssets.load(cache_dir)
    except VmError as err:
        return str(err)
    return None


def run_in_vm(
    script: str,
    timeout_s: float = 180.0,
    *,
    args: Sequence[str] = (),
    env: Mapping[str, str] | None = None,
    clock: Clock = "icount",
    modules: Sequence[str] = DEFAULT_MODULES,
    smp: int = 1,
    memory_mb: int = 1024,
    python: str = sys.executable,
    cwd: Path = REPO_ROOT,
    share: Sequence[Path] = (),
    cache_dir: Path = DEFAULT_CACHE,
) -> VmResult:
    """Boot the netem VM, run ``script`` with ``python`` as root in ``cwd``, power off.

    ``script`` naming an existing ``.py`` file is run in place; any other string is Python
    source. The guest sees the host's files read-only at their own paths; ``cwd``, the script,
    the interpreter and ``share`` stay visible even under /tmp, /run or /var/tmp (VM-private
    tmpfs otherwise). Raises VmError when the VM fails or ``timeout_s`` (wall clock, boot
    included) passes; the script's own failure is a non-zero ``returncode``.
    """
    if clock not in ("realtime", "icount"):
        raise ValueError(f"clock must be 'realtime' or 'icount', got {clock!r}")
    assets = VmAssets.load(cache_dir)
    job = Path(tempfile.mkdtemp(prefix="netemvm-"))
    try:
        argv0 = _stage_script(script, job)
        keep = kept_paths([cwd, Path(argv0), *_interpreter_paths(python), *share])
        _write_runner(job, [python, argv0, *args], env or {}, cwd)
        command = qemu_command(assets, job, clock=clock, modules=modules, smp=smp,
                               memory_mb=memory_mb, keep=keep)
        started = time.monotonic()
        _run_qemu(command, job, timeout_s)
        return _collect(job, time.monotonic() - started)
    finally:
        shutil.rmtree(job, ignore_errors=True)


def qemu_command(
    assets: VmAssets,
    job: Path,
    *,
    clock: Clock,
    modules: Sequence[str],
    smp: int,
    memory_mb: int,
    keep: Sequence[str] = (),
) -> list[str]:
    """The QEMU command line for one run (pure: builds the list, starts nothing)."""
    cmdline = [
        "console=ttyS0", "panic=-1", "quiet", "mitigations=off", "cryptomgr.notests",
        "tsc=reliable", "netemvm.cache=loose", f"netemvm.moddir={assets.moddir}",
        f"netemvm.modules={','.join(modules)}",
    ]
    if keep:
        cmdline.append(f"netemvm.keep={','.join(keep)}")
    if clock == "icount":
        # Busy-wait calibrations cost real seconds when every instruction is 1 virtual ns:
        # the TSC runs at exactly 1 GHz here, and HPET stands in for the local APIC timer.
        cmdline += ["noapictimer", "tsc_early_khz=1000000"]
        accel = ["-accel", "tcg", "-icount", "shift=0,sleep=off"]
    else:
        accel = ["-accel", "tcg,thread=multi"]
    vcpus = 1 if clock == "icount" else smp
    return [
        QEMU, *accel, "-M", "pc", "-cpu", "max,la57=off", "-smp", str(vcpus),
        "-m", str(memory_mb), "-display", "none", "-monitor", "none", "-nic", "none",
        "-no-reboot", "-serial", f"file:{job / 'console.log'}",
        "-kernel", str(assets.kernel), "-initrd", str(assets.initrd), "-append", " ".join(cmdline),
        "-fsdev", "local,id=hostroot,path=/,security_model=none,readonly=on,multidevs=remap",
        "-device", "virtio-9p-pci,fsdev=hostroot,mount_tag=hostroot",
        "-fsdev", f"local,id=job,path={job},security_model=none",
        "-device", "virtio-9p-pci,fsdev=job,mount_tag=job",
    ]


def kept_paths(paths: Sequence[Path]) -> list[str]:
    """Outermost directories among ``paths`` that lie under a VM-private dir (pure)."""
    dirs: set[Path] = set()
    for path in paths:
        if str(path).startswith(JOB_DIR_IN_VM):
            continue
        resolved = Path(os.path.abspath(path))
        directory = resolved.parent if resolved.is_file() else resolved
        for private in VM_PRIVATE_DIRS:
            if directory.is_relative_to(private) and directory != Path(private):
                dirs.add(directory)
    for text in map(str, dirs):
        if " " in text or "," in text:
            raise ValueError(f"cannot share {text!r} with the VM: no spaces or commas in paths")
    outermost = [d for d in dirs if not any(d != o and d.is_relative_to(o) for o in dirs)]
    return sorted(map(str, outermost))


def _interpreter_paths(python: str) -> list[Path]:
    """The virtualenv or prefix of ``python`` and of the interpreter it links to."""
    exe = Path(python)
    return [exe.parent.parent, Path(os.path.realpath(exe)).parent.parent]


def _stage_script(script: str, job: Path) -> str:
    """Path, as the guest sees it, of the file to run (source is written into the job)."""
    candidate = Path(script)
    if script.endswith(".py") and "\n" not in script and candidate.is_file():
        return str(candidate.resolve())
    (job / "script.py").write_text(script)
    return f"{JOB_DIR_IN_VM}/script.py"


def _write_runner(job: Path, argv: Sequence[str], env: Mapping[str, str], cwd: Path) -> None:
    """run.sh, which init.sh runs in the guest's chroot: output and status go to the job."""
    exports = "".join(f"export {k}={shlex.quote(v)}\n" for k, v in env.items())
    out = JOB_DIR_IN_VM
    (job / "run.sh").write_text(
        f"cd {shlex.quote(str(cwd))} || {{ echo 97 > {out}/rc; exit 97; }}\n"
        f"{exports}"
        f"{shlex.join(argv)} > {out}/stdout 2> {out}/stderr\n"
        f"echo $? > {out}/rc\n"
    )


def _run_qemu(command: Sequence[str], job: Path, timeout_s: float) -> None:
    """Run QEMU to completion; raise VmError on timeout or QEMU's own failure."""
    with subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True) as proc:
        try:
            qemu_out, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            raise VmError(f"VM did not finish within {timeout_s:.0f} s; console:\n"
                          f"{_tail(job / 'console.log')}\nscript stdout so far:\n"
                          f"{_tail(job / 'stdout')}\nscript stderr so far:\n"
                          f"{_tail(job / 'stderr')}") from None
    if proc.returncode != 0:
        raise VmError(f"{QEMU} exited with {proc.returncode}: {qemu_out.strip()}\n"
                      f"console:\n{_tail(job / 'console.log')}")


def _collect(job: Path, wall_s: float) -> VmResult:
    """Read the job's results; raise VmError when the guest left no exit status."""
    console = _read(job / "console.log")
    rc_text = _read(job / "rc").strip()
    if not rc_text.lstrip("-").isdigit():
        raise VmError(f"the VM powered off without the script's exit status; console:\n"
                      f"{_tail(job / 'console.log')}")
    return VmResult(returncode=int(rc_text), stdout=_read(job / "stdout"),
                    stderr=_read(job / "stderr"), console=console, wall_s=wall_s)


def _read(path: Path) -> str:
    return path.read_text(errors="replace") if path.is_file() else ""


def _tail(path: Path, lines: int = 40) -> str:
    return "\n".join(_read(path).splitlines()[-lines:])


if __name__ == "__main__":  # python tests/vm/netemvm.py [-c CODE | FILE.py] [--realtime]
    _argv = sys.argv[1:]
    _clock: Clock = "realtime" if "--realtime" in _argv else "icount"
    _argv = [a for a in _argv if a != "--realtime"]
    _code = _argv[1] if _argv[:1] == ["-c"] else (_argv[0] if _argv else "print('hello')")
    _res = run_in_vm(_code, clock=_clock)
    sys.stdout.write(_res.stdout)
    sys.stderr.write(_res.stderr)
    print(f"[netemvm] rc={_res.returncode} wall={_res.wall_s:.1f}s", file=sys.stderr)
    os._exit(_res.returncode)
