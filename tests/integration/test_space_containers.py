"""Two robot containers on the two labelled networks: they reach each other, unprivileged.

This is the envelope every space runs in (rune_master.site.containers.space_create_options),
checked on a real engine: management and experiment networks both carry traffic between
spaces, and a robot has no privilege, no capability and no Docker socket.
"""

from __future__ import annotations

import contextlib
import json
from ipaddress import IPv4Network
from pathlib import Path

import docker.errors
import pytest
from leftovers import remove_and_check

from rune_master.ops.verify import engine_traces
from rune_master.site.containers import DockerRuntime
from rune_master.site.labels import selector
from rune_master.site.resources import SpaceSpec
from rune_master.site.shared_runtime import (
    SHARED_RUNTIME_PATHS,
    SharedRuntimes,
    is_kept,
    labels,
    volume_names,
    whole_volume,
)
from rune_master.site.subnets import BLOCK_PREFIX, DEFAULT_POOL, pick_subnets

pytestmark = pytest.mark.docker

# A UDP echo server: what one space answers on every network it is attached to.
ECHO_SERVER = """
import socket
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("0.0.0.0", 9000))
while True:
    data, peer = s.recvfrom(2048)
    s.sendto(b"echo:" + data, peer)
"""

PROBE = """
import json, socket, sys
out = {}
for ip in sys.argv[1:]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(1.0)
    got = None
    for _ in range(5):
        s.sendto(b"hi", (ip, 9000))
        try:
            got = s.recv(2048).decode()
            break
        except TimeoutError:
            continue
    out[ip] = got
status = open("/proc/self/status").read().splitlines()
out["caps"] = {l.split(":")[0]: l.split()[1] for l in status if l.startswith("Cap")}
out["socket"] = __import__("os").path.exists("/var/run/docker.sock")
print(json.dumps(out))
"""


def _start_pair(runtime: DockerRuntime, exp: str, image: str,
                share_runtime: bool = False) -> tuple[str, str, str, str]:
    runtime_id = runtime.image_id(image) if share_runtime else ""
    blocks = pick_subnets(exp, 2, runtime.used_subnets())
    mgmt = runtime.create_network(exp, f"rune-{exp}-management", "management", blocks[0])
    expn = runtime.create_network(exp, f"rune-{exp}-experiment", "experiment", blocks[1])
    names = []
    for space in ("rb01", "rb02"):
        spec = SpaceSpec(experiment=exp, space=space, kind="robot", image=image,
                         networks=[mgmt, expn], entrypoint=["/opt/rune/bin/python", "-c"],
                         command=[ECHO_SERVER], runtime_id=runtime_id)
        names.append(runtime.run_space(spec))
    return names[0], names[1], mgmt, expn


def _exec(client, container: str, cmd: list[str]) -> tuple[int, str]:
    """A probe in a space's container (the testbed itself runs nothing in one)."""
    result = client.containers.get(container).exec_run(cmd)
    return int(result.exit_code), result.output.decode(errors="replace")


def test_robots_reach_each_other_on_both_networks(docker_client, robot_image, experiment_id):
    runtime = DockerRuntime(docker_client)
    a, b, mgmt, expn = _start_pair(runtime, experiment_id, robot_image)
    for src, dst in ((a, b), (b, a)):
        ips = runtime.addresses(dst)
        assert set(ips) == {mgmt, expn}
        code, out = _exec(docker_client, src, ["/opt/rune/bin/python", "-c", PROBE,
                                       ips[mgmt], ips[expn]])
        assert code == 0, out
        result = json.loads(out.strip().splitlines()[-1])
        assert result[ips[mgmt]] == "echo:hi", f"{src} -> {dst} on management"
        assert result[ips[expn]] == "echo:hi", f"{src} -> {dst} on experiment"


def test_robot_container_is_unprivileged(docker_client, robot_image, experiment_id):
    runtime = DockerRuntime(docker_client)
    a, _, mgmt, _ = _start_pair(runtime, experiment_id, robot_image)
    attrs = docker_client.containers.get(a).attrs
    host = attrs["HostConfig"]
    assert host["Privileged"] is False
    assert host["CapDrop"] == ["ALL"] and not host["CapAdd"]
    assert "no-new-privileges" in host["SecurityOpt"]
    assert not any("docker.sock" in (m.get("Source") or "") for m in attrs["Mounts"])
    # and nothing else but its log volume, labelled as the experiment's (so teardown and
    # `make down` find it): no anonymous volume of the image's
    (mount,) = attrs["Mounts"]
    assert (mount["Type"], mount["Destination"]) == ("volume", "/var/log/rune")
    volume = docker_client.volumes.get(mount["Name"])
    assert volume.attrs["Labels"]["rune.experiment"] == experiment_id
    assert not docker_client.images.get(robot_image).attrs["Config"].get("Volumes")
    assert host["NanoCpus"] > 0 and host["Memory"] > 0 and host["PidsLimit"] > 0
    ips = runtime.addresses(a)
    code, out = _exec(docker_client, a, ["/opt/rune/bin/python", "-c", PROBE, ips[mgmt]])
    result = json.loads(out.strip().splitlines()[-1])
    assert code == 0
    assert result["caps"]["CapEff"] == "0000000000000000"
    assert result["caps"]["CapBnd"] == "0000000000000000"
    assert result["socket"] is False


def test_space_networks_are_labelled_and_internal(docker_client, robot_image, experiment_id):
    runtime = DockerRuntime(docker_client)
    _, _, mgmt, expn = _start_pair(runtime, experiment_id, robot_image)
    for name, role in ((mgmt, "management"), (expn, "experiment")):
        net = docker_client.networks.get(name)
        assert net.attrs["Labels"]["rune.experiment"] == experiment_id
        assert net.attrs["Labels"]["rune.role"] == role
        assert net.attrs["Internal"] is True
        # its own block of the pool, never one of the engine's default pools
        subnet = IPv4Network(net.attrs["IPAM"]["Config"][0]["Subnet"])
        assert subnet.subnet_of(DEFAULT_POOL) and subnet.prefixlen == BLOCK_PREFIX


def _mapped(pid: int, path: str) -> set[str]:
    """The device:inode of the file ``path`` as process ``pid`` maps it."""
    lines = Path(f"/proc/{pid}/maps").read_text().splitlines()
    return {line.split()[3] + ":" + line.split()[4] for line in lines if line.endswith(path)}


@pytest.mark.root
def test_the_robots_of_one_image_map_one_copy_of_its_runtime_read_only_kept_for_the_next_run(
        docker_client, robot_image, experiment_id):
    runtime = DockerRuntime(docker_client)
    a, b, _, _ = _start_pair(runtime, experiment_id, robot_image, share_runtime=True)
    files = {}
    for name in (a, b):
        init = docker_client.containers.get(name).attrs["State"]["Pid"]
        (python,) = Path(f"/proc/{init}/task/{init}/children").read_text().split()
        files[name] = _mapped(int(python), "/usr/bin/python3.11")
        code, out = _exec(docker_client, name, ["/opt/rune/bin/python", "-c",
                                        "open('/usr/lib/x', 'w')"])
        assert code != 0 and "Read-only file system" in out, out
    # one file of the engine's host, the same pages for both (not a FUSE copy each)
    assert files[a] and files[a] == files[b], files
    volumes = {m["Destination"]: m["Name"]
               for m in docker_client.containers.get(a).attrs["Mounts"]}
    assert set(volumes) == {"/var/log/rune", "/usr/bin", "/usr/lib", "/opt/rune"}
    image_id = docker_client.images.get(robot_image).id
    created = {}
    for path in SHARED_RUNTIME_PATHS:
        attrs = docker_client.volumes.get(volumes[path]).attrs
        assert attrs["Labels"]["rune.role"] == "runtime" and is_kept(attrs["Labels"])
        assert attrs["Labels"]["rune.image.id"] == image_id
        assert "rune.experiment" not in attrs["Labels"], "no experiment's to take away"
        created[path] = attrs["CreatedAt"]
    # the experiment's removal leaves the copy; the next experiment mounts it as it is
    remove_and_check(docker_client, experiment_id)
    again = f"{experiment_id}b"
    try:
        c, _, _, _ = _start_pair(DockerRuntime(docker_client), again, robot_image,
                                 share_runtime=True)
        mounts = {m["Destination"]: m["Name"]
                  for m in docker_client.containers.get(c).attrs["Mounts"]}
        for path in SHARED_RUNTIME_PATHS:
            assert mounts[path] == volumes[path]
            assert docker_client.volumes.get(mounts[path]).attrs["CreatedAt"] == created[path]
    finally:
        remove_and_check(docker_client, again)
    left = {v.name for v in docker_client.volumes.list(filters=selector())}
    assert set(volumes.values()) - {volumes["/var/log/rune"]} <= left
    traces = {t.name for t in engine_traces(docker_client)}
    assert not traces & set(volumes.values()), "a kept copy is a cache, not a leftover"


@pytest.mark.root
def test_a_copy_cut_short_is_filled_again_and_an_earlier_build_s_removed(
        docker_client, robot_image):
    image_id = docker_client.images.get(robot_image).id
    ours, earlier = volume_names(image_id), volume_names("sha256:" + "e" * 64)
    for name in [*ours.values(), whole_volume(image_id)]:
        with contextlib.suppress(docker.errors.NotFound):
            docker_client.api.remove_volume(name)
    # a crash while the engine copied: the volumes there, part of the files in, no mark
    half = docker_client.volumes.create(ours["/opt/rune"], labels=labels(robot_image, image_id))
    Path(half.attrs["Mountpoint"], "half").write_text("cut short")
    for name in [*earlier.values(), whole_volume("sha256:" + "e" * 64)]:
        docker_client.volumes.create(name, labels=labels(robot_image, "sha256:" + "e" * 64))
    SharedRuntimes(docker_client).ensure(robot_image, image_id)
    opt = Path(docker_client.volumes.get(ours["/opt/rune"]).attrs["Mountpoint"])
    assert (opt / "bin" / "python").exists() and not (opt / "half").exists()
    assert docker_client.volumes.get(whole_volume(image_id))
    names = {v.name for v in docker_client.volumes.list(filters=selector())}
    assert not names & {*earlier.values(), whole_volume("sha256:" + "e" * 64)}
    assert not docker_client.containers.list(all=True, filters=selector())
