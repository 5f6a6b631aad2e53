"""``rune check-space IMAGE`` on real images, in real experiments (fast mode).

The SDK's example robot, the C robot and the project's own robot pass. Robot images broken on
purpose, each a layer of a few lines on
an image that passes, fail with the right message at the right step and exit status 1:

* ``wrong version``: the project's robot stating protocol version 2;
* ``malformed``: the example robot sending one report whose trajectory goes back in time;
* ``silent``: a container that never connects to anything;
* ``mute``: the example robot that takes part in every barrier but never reports to the Map
  Manager;
* ``late``: the example robot taking 15 s over step 5, past the master's barrier timeout;
* ``bad-arrival``: the example robot whose arrival at barrier 2 is not an arrival.
"""

from __future__ import annotations

import io
import tarfile

import pytest

from rune_master.check_space import findings
from rune_master.cli import main
from rune_master.site.labels import PROJECT, PROJECT_KEY

pytestmark = [pytest.mark.docker, pytest.mark.root, pytest.mark.slow]

WRONG_VERSION = '''
import runpy
import runespace.barrier_client, runespace.network
runespace.barrier_client.PROTOCOL_VERSION = 2
runespace.network.PROTOCOL_VERSION = 2
runpy.run_module("robot", run_name="__main__", alter_sys=True)
'''

MALFORMED = '''
import runpy
from runespace.network import ManagementLink
real = ManagementLink.report
def report(self, step, trajectory):
    if step != 3:
        return real(self, step, trajectory)
    self.send(b'{"kind":"report","id":"%s","step":3,"trajectory":[[9,0,0],[1,1,1]]}'
              % self.robot.encode())
ManagementLink.report = report
runpy.run_path("/opt/straight-robot/robot.py", run_name="__main__")
'''

SILENT = '''
import time
time.sleep(3600)
'''

MUTE = '''
import runpy
from runespace.network import ManagementLink
ManagementLink.report = lambda self, step, trajectory: None
runpy.run_path("/opt/straight-robot/robot.py", run_name="__main__")
'''

LATE = '''
import runpy, time
from runespace.network import ManagementLink
real = ManagementLink.report
def report(self, step, trajectory):
    if step == 5:
        time.sleep(15)  # past the master's barrier timeout (10 s)
    return real(self, step, trajectory)
ManagementLink.report = report
runpy.run_path("/opt/straight-robot/robot.py", run_name="__main__")
'''

BAD_ARRIVAL = '''
import runpy
from runespace.barrier_client import BarrierClient
from runespace.wsframes import text_frame
real = BarrierClient.send_arrival
def send_arrival(self, step, report=None):
    if step != 2:
        return real(self, step, report)
    self._sock.sendall(text_frame(b'{"type":"arrive","step":"two"}', mask=True))
BarrierClient.send_arrival = send_arrival
runpy.run_path("/opt/straight-robot/robot.py", run_name="__main__")
'''

#: the first 120 bytes of the master's reason, as its close frame carries them
CLOSE_REASON = ("sent a malformed arrival '{\"type\":\"arrive\",\"step\":\"two\"}': step: "
                "Input should be a valid integer, unable to parse string")

BROKEN = {"bad-arrival": ("straight-robot", BAD_ARRIVAL),
          "wrong-version": ("robot", WRONG_VERSION), "malformed": ("straight-robot", MALFORMED),
          "silent": ("straight-robot", SILENT), "mute": ("straight-robot", MUTE),
          "late": ("straight-robot", LATE)}


def _build(docker_client, ref: str, base: str, script: str) -> None:
    dockerfile = (f"FROM {base}\nCOPY broken.py /opt/broken.py\n"
                  'ENTRYPOINT ["/opt/rune/bin/python", "/opt/broken.py"]\n').encode()
    context = io.BytesIO()
    with tarfile.open(fileobj=context, mode="w") as tar:
        for name, data in (("Dockerfile", dockerfile), ("broken.py", script.encode())):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    context.seek(0)
    docker_client.images.build(fileobj=context, custom_context=True, tag=ref, rm=True,
                               network_mode="none", labels={PROJECT_KEY: PROJECT})


@pytest.fixture()
def broken_image(request, docker_client, robot_image, image_tag):
    base, script = BROKEN[request.param]
    ref = f"rune-test-{request.param}:{image_tag}"
    _build(docker_client, ref, f"{base}:{image_tag}", script)
    yield ref
    docker_client.images.remove(ref, force=True)


def _check(image: str, tmp_path, monkeypatch, repo_root, capsys) -> tuple[int, str]:
    monkeypatch.chdir(repo_root)  # compose/generated is repo-relative
    code = main(["check-space", image, "--results", str(tmp_path)])
    return code, capsys.readouterr().out


@pytest.mark.parametrize("image", ["straight-robot", "c-robot", "robot"])
def test_the_example_robots_and_the_projects_pass(image, tmp_path, monkeypatch, repo_root,
                                                  capsys, docker_client, robot_image,
                                                  image_tag, root_user) -> None:
    code, out = _check(image, tmp_path, monkeypatch, repo_root, capsys)
    assert code == 0, out
    assert out.startswith(f"check-space {image}: pass: rb02 arrived in ")
    assert "0 collisions" in out


@pytest.mark.parametrize(("broken_image", "expected"), [
    ("wrong-version", ["step 0: wrong version: speaks space protocol 2; the master speaks 1 "
                       "(header Rune-Protocol)"]),
    ("malformed", ["step 3: malformed: sent '{\"kind\":\"report\",\"id\":\"rb02\",\"step\":3,"
                   "\"trajectory\":[[9,0,0],[1,1,1]]}': report.trajectory: Value error, trajectory "
                   "waypoint times must not decrease (1 error(s)); expected a report (Table "
                   "5.2)"]),
    ("silent", ["step 0: late: missed barrier 0 (timeout 33 s)",
                "step 0: never reported: it never said hello to the Map Manager (TCP 7100 on "
                "the management network, docs/spaces.md)"]),
    ("mute", ["step 2: never reported: no report for 3 steps in a row (steps 0-2); expected "
              "one report per step"]),
    ("late", ["step 6: late: missed barrier 6 (timeout 10 s)"]),
    ("bad-arrival", [
        # the master closed its channel with code 4400 and the reason (120 bytes of it)
        f"step 2: crashed: ConnectionError: the master closed the barrier channel: received 4400 "
        f"(private use) {CLOSE_REASON}; then sent 4400 (private use) {CLOSE_REASON} (in step 2)",
        "step 2: malformed: sent a malformed arrival '{\"type\":\"arrive\","
                     "\"step\":\"two\"}': step: Input should be a valid integer, unable to "
                     "parse string as an integer; expected {\"type\": \"arrive\", \"step\": "
                     "k, \"report\": null}"]),
], indirect=["broken_image"])
def test_a_broken_robot_fails_with_the_right_message(broken_image, expected, tmp_path,
                                                     monkeypatch, repo_root, capsys,
                                                     docker_client, root_user) -> None:
    code, out = _check(broken_image, tmp_path, monkeypatch, repo_root, capsys)
    assert code == 1, out
    lines = out.splitlines()
    assert lines[0] == f"check-space {broken_image}: FAIL ({len(expected)} problem" + \
        ("s)" if len(expected) > 1 else ")"), out
    assert [line.strip() for line in lines[1:-1]] == expected, out
    # the run went on without it: the reference robot arrived (else that would be a problem)
    (folder,) = tmp_path.glob("check-space-*")
    assert [f.line() for f in findings(folder).findings] == expected
