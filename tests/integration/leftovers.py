"""What a test leaves on the engine: its own leftovers fail it, the engine's bug is only noted.

Docker Engine 20.10 sometimes refuses to remove a network for endpoints that no container has
(its stored endpoint count drifted, moby/moby#42119; fixed in Engine 28.1). The testbed's
teardown tells the two apart (:class:`rune_master.site.containers.Leftover`); so do the tests: a
resource that is left for any other reason is a bug of ours and fails the test, a miscounted
network is recorded and listed at the end of the session, where ``make test`` shows it.
"""

from __future__ import annotations

import docker

from rune_master.site.containers import DockerRuntime
from rune_master.site.labels import selector
from rune_master.site.resources import Leftover
from rune_master.site.shared_runtime import is_kept

#: Networks the engine would not let go of this session (shown in the terminal summary).
ENGINE_MISCOUNTS: list[str] = []


def remove_and_check(client: docker.DockerClient, experiment: str) -> None:
    """Remove what a test made for ``experiment``; anything that will not go, but the engine's
    miscounted networks, fails it."""
    left = DockerRuntime(client).remove(experiment).left
    ENGINE_MISCOUNTS.extend(x.name for x in left if x.engine_miscount)
    own = [x.text() for x in left if not x.engine_miscount]
    assert not own, "teardown left: " + "; ".join(own)


def assert_nothing_left(client: docker.DockerClient, experiment: str | None = None) -> None:
    """No labelled container, network or volume is left (of one experiment, or of any), but
    the images' kept runtimes, which outlive runs on purpose."""
    left: list[Leftover] = []
    if (client.containers.list(all=True, filters=selector(experiment), ignore_removed=True)
            or client.networks.list(filters=selector(experiment))
            or [v for v in client.volumes.list(filters=selector(experiment))
                if not is_kept(v.attrs.get("Labels"))]):
        left = DockerRuntime(client).remove(experiment).left
        own = [x.text() for x in left if not x.engine_miscount]
        ENGINE_MISCOUNTS.extend(x.name for x in left if x.engine_miscount)
        assert not own, "left behind: " + "; ".join(own)
        assert left, "labelled resources were left, and only a second teardown removed them"
