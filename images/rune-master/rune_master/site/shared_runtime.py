"""One read-only copy of an image's runtime for every space of it, kept from run to run.

Under fuse-overlayfs (these machines) every container reads its image's files through a FUSE
mount of its own, so the kernel kept one page-cache copy per container: measured, 25 MB per
robot of libpython, numpy and pydantic, and a step's code fetched cold from memory in each of
100 robots in turn. The spaces of one image therefore mount :data:`SHARED_RUNTIME_PATHS` from
volumes, plain directories of the engine's host, so that one page-cache copy serves them all.

The engine copies an image's content into an empty volume when a container that mounts it is
created; a container created and removed unstarted fills them. They are named after the image's
id and carry no experiment's label, so they outlive the run that filled them, like the image
itself: the next run of the same build mounts them as they are (filling them took 3.9 s for the
robot image, and deleting them up to 2.3 s at the end of a run, while the engine still had
every space's mappings to drop). ``rune down`` (``make down``) removes them with everything
else, and a run of a rebuilt image removes the copies of its earlier builds that nothing uses.

A fourth, empty volume says that a copy is whole: it is made only once the filling container
has been created, so a copy that a crash cut short is seen and filled again rather than mounted.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Mapping

import docker
import docker.errors
import docker.types

from rune_master.site.labels import EXPERIMENT_KEY, PROJECT, PROJECT_KEY, ROLE_KEY

#: What the spaces of one image share, read-only. Not /usr itself: the engine mounts its init
#: at /usr/sbin (/sbin on a merged /usr) and needs that mount point writable.
SHARED_RUNTIME_PATHS = ("/usr/bin", "/usr/lib", "/opt/rune")
ROLE = "runtime"
IMAGE_KEY = "rune.image"  # the image's name, as the spaces ran it
IMAGE_ID_KEY = "rune.image.id"


def volume_names(image_id: str) -> dict[str, str]:
    """Path in a container → the volume holding the copy of it of image ``image_id``."""
    return {path: f"{_prefix(image_id)}{path.replace('/', '-')}" for path in SHARED_RUNTIME_PATHS}


def whole_volume(image_id: str) -> str:
    """The empty volume that says the copy of image ``image_id`` is whole."""
    return f"{_prefix(image_id)}-whole"


def _prefix(image_id: str) -> str:
    return f"rune-runtime-{image_id.removeprefix('sha256:')[:12]}"


def labels(image: str, image_id: str) -> dict[str, str]:
    """The project's, so that ``rune down`` finds them; no experiment's, so that none takes
    them away."""
    return {PROJECT_KEY: PROJECT, ROLE_KEY: ROLE, IMAGE_KEY: image, IMAGE_ID_KEY: image_id}


def is_kept(resource_labels: Mapping[str, str] | None) -> bool:
    """Whether a labelled resource is a kept runtime (a cache, as images are), not a run's."""
    found = resource_labels or {}
    return found.get(ROLE_KEY) == ROLE and EXPERIMENT_KEY not in found


def mounts(image_id: str) -> list[docker.types.Mount]:
    """A space's read-only mounts of its image's copy (already filled: no copy again)."""
    return [docker.types.Mount(target=path, source=volume, type="volume", read_only=True,
                               no_copy=True)
            for path, volume in volume_names(image_id).items()]


def kept(client: docker.DockerClient) -> dict[str, list[str]]:
    """The kept copies on the engine: image (name@id) → its volumes."""
    found: dict[str, list[str]] = {}
    for volume in client.volumes.list(filters={"label": [f"{PROJECT_KEY}={PROJECT}",
                                                         f"{ROLE_KEY}={ROLE}"]}):
        tags = volume.attrs.get("Labels") or {}
        if is_kept(tags):
            image = f"{tags.get(IMAGE_KEY, '?')}@{tags.get(IMAGE_ID_KEY, '?')[:19]}"
            found.setdefault(image, []).append(str(volume.name))
    return found


class SharedRuntimes:
    """The copies one engine holds, made at most once each (the first space of an image that
    bring-up starts makes it; those started at the same time wait for it)."""

    def __init__(self, client: docker.DockerClient) -> None:
        self.client = client
        self._lock = threading.Lock()
        self._ready: set[str] = set()  # image ids whose copy this process has seen whole

    def image_id(self, image: str) -> str:
        try:
            return str(self.client.images.get(image).id)
        except docker.errors.ImageNotFound as e:
            raise RuntimeError(f"image {image} is not on the engine: run `make images`") from e

    def ensure(self, image: str, image_id: str) -> None:
        """The copy of ``image`` (whose id is ``image_id``) whole on the engine; the copies of
        its earlier builds that no container mounts removed."""
        with self._lock:
            if image_id in self._ready:
                return
            if not self._exists(whole_volume(image_id)):
                self._fill(image, image_id)
            self._prune(image, image_id)
            self._ready.add(image_id)

    def _fill(self, image: str, image_id: str) -> None:
        tags = labels(image, image_id)
        names = volume_names(image_id)
        for volume in names.values():  # left half-filled by a crash: the engine copies only
            self._remove(volume)         # into an empty volume
        targets = []
        for path, volume in names.items():
            self.client.volumes.create(volume, labels=tags)
            targets.append(docker.types.Mount(target=path, source=volume, type="volume",
                                              read_only=True))
        filler = self.client.containers.create(
            image_id, name=f"{_prefix(image_id)}-filling", labels=tags, mounts=targets,
            network_disabled=True, entrypoint=["true"], command=[])
        filler.remove(force=True)
        self.client.volumes.create(whole_volume(image_id), labels=tags)

    def _prune(self, image: str, image_id: str) -> None:
        """Earlier builds' copies: the mark first, so that one only partly removed (a run of
        that build still mounts it) is never taken as whole again."""
        old = self.client.volumes.list(filters={"label": [f"{IMAGE_KEY}={image}"]})
        old = [v for v in old if is_kept(v.attrs.get("Labels"))
               and (v.attrs.get("Labels") or {}).get(IMAGE_ID_KEY) != image_id]
        for volume in sorted(old, key=lambda v: not str(v.name).endswith("-whole")):
            with contextlib.suppress(docker.errors.APIError):  # 409: still mounted
                volume.remove()

    def _exists(self, volume: str) -> bool:
        try:
            self.client.volumes.get(volume)
        except docker.errors.NotFound:
            return False
        return True

    def _remove(self, volume: str) -> None:
        with contextlib.suppress(docker.errors.NotFound):
            self.client.api.remove_volume(volume)
