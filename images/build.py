"""Build the testbed's three images with no registry and no network inside any container.

Air-gapped testbeds (StarBED's kind) and these machines share two limits: the engine may have no
image to start from, and a container cannot reach the package index. So every layer is made from
what the host can fetch, and each is cached under a hash of its inputs:

  rune-base:<key>       Debian bookworm + images/base/packages.txt; from an official Debian image
                        when the engine has or can pull one, else bootstrapped with debootstrap
                        (kept as a tarball in .cache/base so a pruned engine re-imports it in
                        seconds)
  rune-runtime:<key>    base + the /opt/rune venv holding the pinned third-party wheels, installed
                        from a wheelhouse the host built (.cache/wheelhouse)
  rune-app:<key>        runtime + the project's one wheel, the layer the three images share
  robot, mapmanager, rune-master:<version>
                        rune-app + the image's entry point (metadata only)
  straight-robot:<version>
                        rune-runtime + the SDK's wheel alone (no project wheel: a robot made
                        from the SDK, as a user's would be) + the example's file
  rune-cbuild:<key>     Debian bookworm + images/cbuild/packages.txt (gcc, libc6-dev), made as
                        the base is; only a build stage uses it
  c-robot:<version>     examples/c-robot/robot.c compiled static on rune-cbuild, alone in an
                        image FROM scratch
  free-tools:<version>  Debian bookworm + examples/free-tools/packages.txt (iperf3, mosquitto,
                        gpsd's client library, …) and its scripts: unmodified programs for
                        free-running spaces
  ros2-tools:<version>  Debian bookworm's Python + ROS 2's wheels from the package index
                        (examples/ros2: rclpy, Fast DDS, std_msgs), installed offline

The SDK (docs/sdk.md) is ``runespace`` as a wheel of its own, ``dist/rune_space-<version>-…whl``
(``make sdk``, or ``images/build.py sdk``): the package folder as it is, with a pyproject made
here that names only the third-party packages it imports.

A second run with nothing changed only hashes the sources and asks the engine for three labels.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
import tomllib
from collections.abc import Iterable
from pathlib import Path

import docker
import docker.errors

from rune_master.site.labels import PROJECT
from rune_master.site.labels import PROJECT_KEY as PROJECT_LABEL

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / ".cache"
INPUTS_LABEL = "rune.inputs"
IMAGES = {"robot": "images/robot", "mapmanager": "images/mapmanager",
          "rune-master": "images/rune-master"}
SOURCE_DIRS = ("channel", "images")
#: Robot module images of examples/: "sdk", the SDK's wheel alone on the shared runtime
#: (docs/sdk.md); "c", a static binary compiled in a stage on the images/cbuild Debian image.
#: "debian": unmodified programs for free-running spaces, Debian's packages (the folder's
#: packages.txt, made as the base is), the wheels of its requirements.txt if it has one
#: (fetched on the host, installed offline: ROS 2's), and the folder's scripts.
EXAMPLES = {"straight-robot": ("examples/straight-robot", "sdk"),
            "c-robot": ("examples/c-robot", "c"),
            "free-tools": ("examples/free-tools", "debian"),
            "ros2-tools": ("examples/ros2", "debian")}
CBUILD = "images/cbuild"
#: The SDK: its distribution name, its package's folder, and the project dependencies (by name;
#: their versions are the project's) that the package imports.
SDK_NAME = "rune-space"
SDK_PACKAGE = "images/common/runespace"
SDK_REQUIRES = ("numpy", "pydantic", "websockets", "python-fcl")
DIST = ROOT / "dist"
#: The optional extras (pyproject's [project.optional-dependencies]) an image adds to the shared
#: runtime: the master exports and serves runs to Foxglove (docs/foxglove.md); no space does.
IMAGE_EXTRAS: dict[str, tuple[str, ...]] = {"rune-master": ("foxglove",)}
SUITE = "bookworm"
MIRROR = os.environ.get("DEBIAN_MIRROR", "http://deb.debian.org/debian")
OFFICIAL_BASES = ("debian:bookworm-slim", "debian:bookworm")


def log(msg: str) -> None:
    print(f"[images] {msg}", flush=True)


def tar_of(folder: Path, name: str) -> bytes:
    """``folder`` as an uncompressed tar whose top folder is ``name``."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        tar.add(folder, arcname=name)
    return buf.getvalue()


def digest(parts: Iterable[bytes]) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(hashlib.sha256(p).digest())
    return h.hexdigest()[:12]


def project_meta() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["project"]


def source_files() -> list[Path]:
    files = [ROOT / "pyproject.toml", ROOT / "requirements/constraints.txt"]
    for d in SOURCE_DIRS:
        for p in sorted((ROOT / d).rglob("*")):
            if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc":
                files.append(p)
    return files


def sources_key() -> str:
    return digest(str(p.relative_to(ROOT)).encode() + b"\0" + p.read_bytes()
                  for p in source_files())


def _requirement_name(spec: str) -> str:
    return re.split(r"[<>=!~\[; ]", spec, maxsplit=1)[0].lower()


def sdk_pyproject(version: str) -> str:
    """The SDK's own pyproject: runespace and the dependencies it imports, nothing else."""
    deps = [d for d in project_meta()["dependencies"] if _requirement_name(d) in SDK_REQUIRES]
    missing = set(SDK_REQUIRES) - {_requirement_name(d) for d in deps}
    if missing:
        raise SystemExit(f"images: the SDK needs {sorted(missing)}, which pyproject.toml's "
                         "dependencies do not name")
    return "\n".join([
        "[build-system]", 'requires = ["setuptools>=68", "wheel"]',
        'build-backend = "setuptools.build_meta"',
        "", "[project]", f'name = "{SDK_NAME}"', f'version = "{version}"',
        'description = "The space protocol of the RUNE testbed: messages, barrier client, and '
        'the SDK to write a robot with (docs/spaces.md, docs/sdk.md)."',
        'requires-python = ">=3.11"', 'license = { text = "BSD-3-Clause" }',
        f"dependencies = {json.dumps(deps)}", "",
        "[tool.setuptools.packages.find]", 'include = ["runespace*"]', "",
        "[tool.setuptools.package-data]", '"*" = ["*.yaml", "*.json", "*.txt"]', ""])


def sdk_key(version: str) -> str:
    package = ROOT / SDK_PACKAGE
    return digest([sdk_pyproject(version).encode(), *(
        str(p.relative_to(package)).encode() + b"\0" + p.read_bytes()
        for p in sorted(package.rglob("*.py")) if "__pycache__" not in p.parts)])


def build_sdk(python: str, version: str, out: Path = DIST) -> Path:
    """``out/rune_space-<version>-py3-none-any.whl``, made from the package folder as it is
    (its build backend fetched as the project wheel's is: on the host, never in an image)."""
    with tempfile.TemporaryDirectory() as tmp:
        stage = Path(tmp) / "sdk"
        shutil.copytree(ROOT / SDK_PACKAGE, stage / "runespace",
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        (stage / "pyproject.toml").write_text(sdk_pyproject(version))
        built = Path(tmp) / "dist"
        subprocess.run([python, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(built),
                        str(stage)], check=True)
        (wheel,) = built.glob("*.whl")
        out.mkdir(parents=True, exist_ok=True)
        target = out / wheel.name
        shutil.copy(wheel, target)
    return target


class Builder:
    def __init__(self, client: docker.DockerClient, python: str) -> None:
        self.client = client
        self.python = python
        self.version = project_meta()["version"]

    # -- engine helpers -------------------------------------------------------------------
    def exists(self, ref: str, inputs: str | None = None) -> bool:
        try:
            image = self.client.images.get(ref)
        except docker.errors.ImageNotFound:
            return False
        return inputs is None or image.labels.get(INPUTS_LABEL) == inputs

    def labels(self, inputs: str) -> dict[str, str]:
        return {PROJECT_LABEL: PROJECT, INPUTS_LABEL: inputs, "rune.version": self.version}

    # -- base -----------------------------------------------------------------------------
    def base(self) -> str:
        return self.debian("rune-base", ROOT / "images/base")

    def debian(self, name: str, folder: Path) -> str:
        """Debian bookworm + ``folder``'s packages.txt, as ``name:<key>``: from an official
        Debian image (apt-get in the build), else bootstrapped on the host."""
        packages = (folder / "packages.txt").read_bytes()
        key = digest([packages, SUITE.encode()])
        ref = f"{name}:{key}"
        if self.exists(ref):
            log(f"{name} {ref}: cached")
            return ref
        official = self.official_base()
        if official:
            log(f"{name} {ref}: from {official} (apt-get inside the build)")
            self.build_context(folder, ref, key, "Dockerfile.debian", {"DEBIAN_IMAGE": official},
                               extra=None if (folder / "Dockerfile.debian").exists()
                               else ROOT / "images/base/Dockerfile.debian")
        else:
            self.import_bootstrapped(ref, key, name, folder)
        return ref

    def official_base(self) -> str | None:
        for ref in OFFICIAL_BASES:
            if self.exists(ref):
                return ref
        if os.environ.get("RUNE_TRY_PULL", "1") == "1":
            for ref in OFFICIAL_BASES[:1]:
                try:
                    self.client.images.pull(ref)
                    return ref
                except docker.errors.APIError as e:
                    log(f"no official base ({ref}: {str(e).splitlines()[0][:80]}); bootstrapping")
        return None

    def import_bootstrapped(self, ref: str, key: str, name: str, folder: Path) -> None:
        tarball = CACHE / "base" / f"{name}-{key}.tar"
        if not tarball.exists():
            self.debootstrap(tarball, folder / "packages.txt")
        log(f"{name} {ref}: importing {tarball.name}")
        changes = [f"LABEL {k}={v}" for k, v in self.labels(key).items()]
        changes += ["ENV LANG=C.UTF-8", "CMD [\"/bin/bash\"]"]
        cmd = ["docker", "import"]
        for change in changes:
            cmd += ["--change", change]
        cmd += [str(tarball), ref]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)

    def debootstrap(self, tarball: Path, package_list: Path) -> None:
        if not shutil.which("debootstrap"):
            sys.exit("images: no base image and no debootstrap; install it (apt-get install "
                     "debootstrap) or give the engine debian:bookworm-slim")
        packages = [line.strip() for line in package_list.read_text()
                    .splitlines() if line.strip() and not line.startswith("#")]
        tarball.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=tarball.parent) as tmp:
            rootfs = Path(tmp) / "rootfs"
            log(f"{tarball.stem}: debootstrap {SUITE} with {len(packages)} packages (a minute "
                "or two)")
            t0 = time.monotonic()
            subprocess.run(["debootstrap", "--variant=minbase", f"--include={','.join(packages)}",
                            SUITE, str(rootfs), MIRROR], check=True, stdout=subprocess.DEVNULL)
            for junk in ("var/cache/apt/archives", "var/lib/apt/lists"):
                for p in (rootfs / junk).glob("*"):
                    if p.is_file():
                        p.unlink()
            partial = tarball.with_suffix(".partial")
            with tarfile.open(partial, "w") as tar:
                tar.add(rootfs, arcname=".")
            partial.rename(tarball)
            log(f"{tarball.stem}: bootstrapped in {time.monotonic() - t0:.0f} s")

    # -- runtime --------------------------------------------------------------------------
    def wheelhouse(self, extras: tuple[str, ...] = ()) -> tuple[Path, str]:
        """The pinned wheels of the project's dependencies, or with ``extras`` of those
        extras' only (an image's own layer on the shared runtime)."""
        constraints = (ROOT / "requirements/constraints.txt").read_bytes()
        meta = project_meta()
        deps = [d for e in extras for d in meta["optional-dependencies"][e]] if extras \
            else meta["dependencies"]
        key = digest([constraints, "\n".join(deps).encode()])
        house = CACHE / "wheelhouse" / (f"extra-{'-'.join(extras)}-{key}" if extras
                                        else f"deps-{key}")
        if not (house / "requirements.txt").exists():
            log(f"wheelhouse: building {len(deps)} pinned requirements into {house.name}")
            tmp = house.with_name(house.name + ".partial")
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            shutil.copy(ROOT / "requirements/constraints.txt", tmp / "constraints.txt")
            (tmp / "requirements.txt").write_text("-c constraints.txt\n" + "\n".join(deps) + "\n")
            subprocess.run([self.python, "-m", "pip", "wheel", "-q", "-w", str(tmp),
                            "-r", str(tmp / "requirements.txt")], check=True)
            shutil.rmtree(house, ignore_errors=True)
            tmp.rename(house)
        return house, key

    #: How the runtime layer is made; a new recipe is a new key. (2: the wheelhouse is copied
    #: in, not bound: an image committed from a container with a bind mount declares a VOLUME
    #: there, and every space container then made an anonymous volume of its own.)
    RUNTIME_RECIPE = b"runtime-2"

    def runtime(self, base: str) -> str:
        house, wheels_key = self.wheelhouse()
        key = digest([self.RUNTIME_RECIPE, base.encode(), wheels_key.encode()])
        ref = f"rune-runtime:{key}"
        if self.exists(ref):
            log(f"runtime {ref}: cached")
            return ref
        log(f"runtime {ref}: installing the wheelhouse into /opt/rune (no network)")
        script = ("python3 -m venv /opt/rune && /opt/rune/bin/pip install -q --no-index "
                  "--no-compile --find-links /tmp/wheels -r /tmp/wheels/requirements.txt "
                  "&& rm -rf /tmp/wheels")
        box = self.client.containers.create(
            base, ["/bin/sh", "-c", script], network_disabled=True,
            labels={PROJECT_LABEL: PROJECT})
        try:
            box.put_archive("/tmp", tar_of(house, "wheels"))
            box.start()
            status = box.wait()["StatusCode"]
            if status != 0:
                sys.exit(f"images: runtime install failed:\n{box.logs().decode()[-3000:]}")
            changes = [f"LABEL {k}={v}" for k, v in self.labels(key).items()]
            changes += ["ENV PATH=/opt/rune/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin"
                        ":/sbin:/bin", "ENV PYTHONUNBUFFERED=1", "CMD [\"/bin/bash\"]"]
            box.commit(repository="rune-runtime", tag=key, changes=changes)
        finally:
            box.remove(force=True)
        return ref

    # -- the three images -----------------------------------------------------------------
    def project_wheel(self, key: str) -> Path:
        out = CACHE / "wheelhouse" / f"project-{key}"
        wheels = list(out.glob("*.whl"))
        if wheels:
            return wheels[0]
        shutil.rmtree(out.parent / "project-build", ignore_errors=True)
        tmp = out.parent / "project-build"
        subprocess.run([self.python, "-m", "pip", "wheel", "-q", "--no-deps",
                        "-w", str(tmp), str(ROOT)], check=True)
        for old in out.parent.glob("project-*"):
            if old != tmp:
                shutil.rmtree(old)
        tmp.rename(out)
        return next(out.glob("*.whl"))

    def build_context(self, folder: Path, ref: str, inputs: str, dockerfile: str,
                      buildargs: dict[str, str], extra: Path | None = None,
                      wheels: Path | None = None) -> None:
        with tempfile.TemporaryDirectory(dir=CACHE) as ctx:
            for p in folder.iterdir():
                if p.is_file():
                    shutil.copy(p, ctx)
            if extra:
                shutil.copy(extra, ctx)
            # an image's extras, installed by its Dockerfile from wheels/ (no network)
            (Path(ctx) / "wheels").mkdir()
            if wheels:
                shutil.copytree(wheels, Path(ctx) / "wheels", dirs_exist_ok=True)
            try:
                self.client.images.build(path=ctx, dockerfile=dockerfile, tag=ref, rm=True,
                                         forcerm=True, buildargs=buildargs,
                                         labels=self.labels(inputs), network_mode="none")
            except docker.errors.BuildError as e:
                tail = "".join(str(c.get("stream", c.get("error", ""))) for c in e.build_log)
                sys.exit(f"images: building {ref} failed:\n{tail[-3000:]}")

    def app(self, runtime: str) -> tuple[str, str]:
        """The shared layer: runtime + project wheel, keyed by the runtime and the sources."""
        key = digest([runtime.encode(), sources_key().encode()])
        ref = f"rune-app:{key}"
        if self.exists(ref):
            log(f"app {ref}: cached")
            return ref, key
        t0 = time.monotonic()
        self.build_context(ROOT / "images/common", ref, key, "Dockerfile",
                           {"RUNTIME_IMAGE": runtime}, extra=self.project_wheel(key))
        log(f"app {ref}: built in {time.monotonic() - t0:.1f} s")
        return ref, key

    def images(self, runtime: str, only: list[str]) -> None:
        app, key = self.app(runtime)
        for name in (n for n in only if n in IMAGES):
            ref = f"{name}:{self.version}"
            wheels, inputs = None, key
            if IMAGE_EXTRAS.get(name):
                wheels, extras_key = self.wheelhouse(IMAGE_EXTRAS[name])
                inputs = digest([key.encode(), extras_key.encode()])
            if self.exists(ref, inputs):
                log(f"{ref}: up to date")
                continue
            self.build_context(ROOT / IMAGES[name], ref, inputs, "Dockerfile",
                               {"APP_IMAGE": app}, wheels=wheels)
            self.client.images.get(ref).tag(name, "latest")
            log(f"{ref}: built")
        for name in (n for n in only if n in EXAMPLES):
            self.example(runtime, name)
        # Superseded builds of ours are dangling now; keep the engine tidy.
        self.client.images.prune(filters={"dangling": True, "label": f"{PROJECT_LABEL}={PROJECT}"})

    def sdk(self) -> Path:
        """The SDK's wheel of these sources, built once (cached under its sources' key)."""
        out = CACHE / "wheelhouse" / f"sdk-{sdk_key(self.version)}"
        wheels = list(out.glob("*.whl"))
        if wheels:
            return wheels[0]
        for old in out.parent.glob("sdk-*"):
            shutil.rmtree(old)
        return build_sdk(self.python, self.version, out)

    def example_wheels(self, name: str, folder: Path) -> tuple[Path, str]:
        """An example's own Python wheels (its requirements.txt, every version pinned by its
        constraints.txt), fetched on the host once: the image installs them offline."""
        files = [folder / "requirements.txt", folder / "constraints.txt"]
        key = digest([f.read_bytes() for f in files if f.exists()])
        house = CACHE / "wheelhouse" / f"example-{name}-{key}"
        if not (house / "requirements.txt").exists():
            log(f"wheelhouse: {name}'s requirements into {house.name}")
            tmp = house.with_name(house.name + ".partial")
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            for f in files:
                if f.exists():
                    shutil.copy(f, tmp / f.name)
            subprocess.run([self.python, "-m", "pip", "wheel", "-q", "-w", str(tmp),
                            "-r", str(tmp / "requirements.txt")], check=True)
            shutil.rmtree(house, ignore_errors=True)
            tmp.rename(house)
        return house, key

    def example(self, runtime: str, name: str) -> None:
        """A robot module image of examples/: the SDK's wheel alone on the runtime (no project
        wheel in it), a C robot's static binary alone, or Debian's programs (and wheels)."""
        where, kind = EXAMPLES[name]
        folder = ROOT / where
        wheels = None
        if kind == "sdk":
            args, made_of = {"RUNTIME_IMAGE": runtime}, sdk_key(self.version)
        elif kind == "debian":
            tools = self.debian("rune-tools", folder)
            args, made_of = {"TOOLS_BASE": tools}, tools
            if (folder / "requirements.txt").exists():  # and Python wheels, fetched here
                wheels, key = self.example_wheels(name, folder)
                made_of = f"{tools}+{key}"
        else:
            cbuild = self.debian("rune-cbuild", ROOT / CBUILD)
            args, made_of = {"BUILD_IMAGE": cbuild}, cbuild
        inputs = digest([made_of.encode(), *(
            p.name.encode() + b"\0" + p.read_bytes() for p in sorted(folder.iterdir())
            if p.is_file())])
        ref = f"{name}:{self.version}"
        if self.exists(ref, inputs):
            log(f"{ref}: up to date")
            return
        self.build_context(folder, ref, inputs, "Dockerfile", args,
                           extra=self.sdk() if kind == "sdk" else None, wheels=wheels)
        made = {"sdk": "from the SDK's wheel", "c": "in C",
                "debian": "from Debian's packages"}[kind]
        log(f"{ref}: built ({made})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    known = [*IMAGES, *EXAMPLES]
    ap.add_argument("names", nargs="*", help=f"some of {', '.join(known)} (default: all), or "
                    "sdk: the SDK's wheel into dist/ (no Docker)")
    ap.add_argument("--python", default=sys.executable, help="interpreter that builds wheels")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    if args.names == ["sdk"]:
        wheel = build_sdk(args.python, project_meta()["version"])
        log(f"sdk: {wheel.relative_to(ROOT)} in {time.monotonic() - t0:.1f} s")
        return 0
    unknown = set(args.names) - set(known)
    if unknown:
        ap.error(f"unknown image(s) {', '.join(sorted(unknown))}; known: {', '.join(known)}, "
                 "or sdk alone")
    CACHE.mkdir(exist_ok=True)
    builder = Builder(docker.from_env(timeout=600), args.python)
    builder.images(builder.runtime(builder.base()), args.names or known)
    log(f"done in {time.monotonic() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
