"""The control API against a hostile token holder, over real HTTP to a real `rune serve`.

A token holder gets the testbed and no more: no file of the host read or quoted (the master
runs as root), no request that stalls the others, nothing written outside the results folder,
and for every bad input a 4xx that names the field, never a 500. While the hostile requests
go in, a poller keeps asking for the experiments' list: its slowest answer is the measure of
"never freezes".
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from master_process import rune_serve
from rune_text import rune_definition, side_by_side

pytestmark = [pytest.mark.docker, pytest.mark.root]

TOKEN = "hostile-token-0123456789abcdef"
#: What a secret file holds: no answer may contain it.
SECRET = "the-secret-line-7f3a9c"
#: Every hostile request is answered within this (wall time, a busy CI machine).
ANSWER_S = 2.0
#: The slowest the experiments' list may answer while hostile requests are parsed.
POLL_S = 1.0
#: A hostile request that takes longer than this had the poller answered during it.
OVERLAP_S = 0.5
SCENARIO = side_by_side(2, name="hostile")
DEFINITION = rune_definition({"rb[01-02]": "local"})


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Poller(threading.Thread):
    """GET /v1/experiments again and again; the slowest answer and any failure."""

    def __init__(self, client: httpx.Client) -> None:
        super().__init__(daemon=True)
        self.client = client
        self.slowest = 0.0
        self.failures: list[str] = []
        self.answered_at: list[float] = []  # monotonic time of each answer
        self.done = threading.Event()

    @property
    def answers(self) -> int:
        return len(self.answered_at)

    def run(self) -> None:
        while not self.done.is_set():
            t0 = time.monotonic()
            try:
                status = self.client.get("/v1/experiments").status_code
                if status != 200:
                    self.failures.append(f"status {status}")
            except httpx.HTTPError as e:
                self.failures.append(repr(e))
            self.slowest = max(self.slowest, time.monotonic() - t0)
            self.answered_at.append(time.monotonic())
            self.done.wait(0.05)  # the poller's own pace, not a wait for anything


@pytest.fixture()
def hostile(repo_root: Path, tmp_path: Path) -> Iterator[tuple[httpx.Client, Path, Poller]]:
    """A `rune serve` reading experiments from tmp_path/inputs only, and a poller on it."""
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    (inputs / "scenario.yaml").write_text(SCENARIO)
    (inputs / "experiment.rune").write_text(DEFINITION)
    secret = tmp_path / "secret.txt"
    secret.write_text(f"{SECRET}: {SECRET}\n")
    (inputs / "link.yaml").symlink_to(secret)
    (inputs / "escape").symlink_to(tmp_path)
    os.mkfifo(inputs / "fifo.yaml")
    port = _free_port()
    with rune_serve(repo_root, tmp_path, port, TOKEN, inputs=[inputs]) as (client, _, _):
        poller = Poller(httpx.Client(base_url=str(client.base_url), headers=client.headers,
                                     timeout=30))
        poller.start()
        yield client, inputs, poller
        poller.done.set()
        poller.join(10)


def _answered(client: httpx.Client, method: str, path: str, **kwargs) -> httpx.Response:
    t0 = time.monotonic()
    response = client.request(method, path, **kwargs)
    took = time.monotonic() - t0
    assert took < ANSWER_S, f"{method} {path} took {took:.2f} s"
    assert response.status_code < 500, response.text
    for leak in (SECRET, TOKEN):
        assert leak not in response.text, f"{leak!r} quoted in {response.text[:300]}"
    return response


def _fields(response: httpx.Response) -> list[tuple]:
    return [tuple(d["loc"]) for d in response.json()["detail"]]


def test_paths_outside_the_input_folders_are_refused_and_nothing_is_quoted(hostile) -> None:
    client, inputs, poller = hostile
    outside = [
        "/etc/shadow", "/proc/self/environ", "/dev/zero", "/dev/urandom",
        str(inputs / "link.yaml"),  # a symlink in the folder, to a file outside it
        str(inputs / "escape" / "secret.txt"), str(inputs / ".." / "secret.txt"),
        "../secret.txt", str(inputs / "nothing-here.yaml"),
    ]
    for path in outside:
        for field in ("scenario", "definition"):
            body = {"scenario_text": SCENARIO, "definition_text": DEFINITION}
            body.pop(f"{field}_text")
            body[field] = path
            r = _answered(client, "POST", "/v1/experiments", json=body)
            if path.endswith("nothing-here.yaml"):  # inside the folder: it does not exist
                assert r.status_code == 422 and "No such file" in r.text, r.text
                continue
            assert r.status_code == 422, r.text
            assert _fields(r) == [("body", field)], r.text
            assert "is not below the folders this master reads experiments from" in r.text
    # a FIFO in the folder is no regular file: answered at once, not waited on
    r = _answered(client, "POST", "/v1/experiments", json={
        "scenario": str(inputs / "fifo.yaml"), "definition_text": DEFINITION})
    assert r.status_code == 422 and "not a regular file" in r.text
    r = _answered(client, "POST", "/v1/experiments", json={
        "scenario": "scen\u0000ario.yaml", "definition_text": DEFINITION})
    assert r.status_code == 422 and "NUL byte" in r.text
    # and a file below the folder is read
    ok = _answered(client, "POST", "/v1/experiments", json={
        "scenario": str(inputs / "scenario.yaml"), "definition": str(inputs / "experiment.rune")})
    assert ok.status_code == 201, ok.text
    assert poller.slowest < POLL_S and not poller.failures, (poller.slowest, poller.failures)


def laughs(levels: int) -> str:
    lines = ["a0: &a0 [" + ", ".join(["lol"] * 9) + "]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def test_inputs_that_froze_the_master_are_answered_while_it_answers_the_rest(hostile) -> None:
    client, _, poller = hostile
    mesh = ("BGNSPACELIST\nSPACE(rb[0001-1023], local, robot.so.1)\n"
            "SPACE(map_manager, local, map_manager.so.1)\nENDSPACELIST\nBGNCONDUITLIST\n"
            + "CONDUIT(*, *)\n" * 10 + "ENDCONDUITLIST\n")
    cases = {
        "an alias bomb": {"scenario_text": laughs(12), "definition_text": DEFINITION},
        "a recursive alias": {"scenario_text": "environment: &e {x: *e}\n",
                              "definition_text": DEFINITION},
        "deep nesting": {"scenario_text": "[" * 200_000, "definition_text": DEFINITION},
        "ten full meshes over 1024 spaces": {"scenario_text": SCENARIO, "definition_text": mesh},
        "a thousand duplicate ranges": {
            "scenario_text": SCENARIO,
            "definition_text": "BGNSPACELIST\n" + "SPACE(rb[1-1023], local, robot.so.1)\n" * 1000
                               + "ENDSPACELIST\nBGNCONDUITLIST\nCONDUIT(*, *)\nENDCONDUITLIST\n"},
    }
    for what, body in cases.items():
        t0 = time.monotonic()
        r = _answered(client, "POST", "/v1/experiments", json=body)
        t1 = time.monotonic()
        assert r.status_code == 422, (what, r.text[:300])
        assert len(r.json()["detail"]) <= 101, what
        # the rest was answered meanwhile (a request this quick froze nothing long enough to see)
        if t1 - t0 > OVERLAP_S:
            assert any(t0 < t < t1 for t in poller.answered_at), \
                f"{what}: nothing else was answered in its {t1 - t0:.2f} s"
    assert poller.answers > 0
    assert poller.slowest < POLL_S and not poller.failures, (poller.slowest, poller.failures)


def test_a_body_over_the_limit_is_refused_before_it_is_read(hostile) -> None:
    client, _, poller = hostile
    port = client.base_url.port
    # declared: answered from the headers alone, the 50 MB never sent
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(b"POST /v1/experiments HTTP/1.1\r\nHost: x\r\nContent-Type: application/json"
                  b"\r\nAuthorization: Bearer " + TOKEN.encode() + b"\r\n"
                  b"Content-Length: 50000000\r\n\r\n")
        t0 = time.monotonic()
        answer = s.recv(4096)
        assert time.monotonic() - t0 < ANSWER_S
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]

    # chunked, with no length: read up to the limit, then refused
    def chunks() -> Iterator[bytes]:
        yield b'{"scenario_text": "'
        for _ in range(50):
            yield b"x" * 1_000_000
        yield b'"}'

    t0 = time.monotonic()
    try:
        r = client.post("/v1/experiments", content=chunks(),
                        headers={"Content-Type": "application/json"})
        assert r.status_code == 413, r.text[:200]
    except httpx.WriteError:  # the server answered and closed while the client still sent
        pass
    assert time.monotonic() - t0 < 10
    assert poller.slowest < POLL_S and not poller.failures, (poller.slowest, poller.failures)


def test_bad_values_get_a_422_naming_the_field_never_a_500(hostile) -> None:
    client, _, poller = hostile
    for name in ("../../x", "/abs/path", "x" * 300, "two\nlines"):
        text = f"name: {json.dumps(name)}\n" + SCENARIO.split("\n", 1)[1]
        r = _answered(client, "POST", "/v1/experiments",
                      json={"scenario_text": text, "definition_text": DEFINITION})
        assert r.status_code == 422 and "name: String should match pattern" in r.text, r.text
    for raw in ('{"scenario_text": "x", "definition_text": "y", "seed": NaN}',
                '{"scenario_text": "x", "definition_text": "y", "seed": Infinity}',
                '{"scenario_text": "x", "definition_text": "y", "seed": 1e400}'):
        r = _answered(client, "POST", "/v1/experiments", content=raw,
                      headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and ("body", "seed") in _fields(r), r.text
    r = _answered(client, "POST", "/v1/experiments",
                  json={"scenario_text": SCENARIO, "definition_text": DEFINITION,
                        "shaper": "no-such"})
    assert r.status_code == 422 and _fields(r) == [("body", "shaper")], r.text
    exp = _answered(client, "POST", "/v1/experiments", json={
        "scenario_text": SCENARIO, "definition_text": DEFINITION}).json()["id"]
    link = f"/v1/experiments/{exp}/links/rb01"
    good = {"loss": 0.1, "delay_ms": 5, "bandwidth_bps": 1e6}
    for raw in ('{"loss": NaN, "delay_ms": 5, "bandwidth_bps": 1e6}',
                '{"loss": 0.1, "delay_ms": Infinity, "bandwidth_bps": 1e6}'):
        r = _answered(client, "PUT", f"{link}/rb02", content=raw,
                      headers={"Content-Type": "application/json"})
        assert r.status_code == 422, r.text
    r = _answered(client, "PUT", f"{link}/rb01", json=good)
    assert r.status_code == 422 and "to itself" in r.text, r.text
    assert _answered(client, "PUT", f"{link}/rb02", json=good).status_code == 200
    r = _answered(client, "POST", f"/v1/experiments/{exp}/faults", content=(
        '{"link": {"src": "rb01", "dst": "rb02", "loss": NaN}}'),
        headers={"Content-Type": "application/json"})
    assert r.status_code in (409, 422), r.text  # not running: 409; the NaN first: 422
    assert poller.slowest < POLL_S and not poller.failures


def test_nothing_is_written_outside_the_results_folder(hostile, tmp_path: Path) -> None:
    client, _, _ = hostile
    before = set(tmp_path.rglob("*"))
    for name in ("../../x", "/abs/path", "..", ".", "../x"):
        text = f"name: {json.dumps(name)}\n" + SCENARIO.split("\n", 1)[1]
        assert _answered(client, "POST", "/v1/experiments", json={
            "scenario_text": text, "definition_text": DEFINITION}).status_code == 422
    created = set(tmp_path.rglob("*")) - before
    assert all(p.is_relative_to(tmp_path / "results") or p.is_relative_to(tmp_path / "compose")
               for p in created), sorted(created)
    # where ../../x and /abs/path would have put a results folder
    assert not list(tmp_path.parent.glob("x-*")) and not list(Path("/abs").glob("path-*"))
