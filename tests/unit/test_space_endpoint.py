"""The space endpoint and the spaces' barrier client, over real sockets on 127.0.0.1.

The master side runs in a thread of its own (its event loop, the real :class:`StepBarrier` and
:class:`SpaceEndpoint`); each space is a real :class:`BarrierClient` in a thread, as it would be in
a container. Only the experiment is a small stand-in: a token table, a ready flag and a config.
"""

from __future__ import annotations

import asyncio
import socket
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from websockets.client import ClientProtocol
from websockets.frames import Frame, Opcode
from websockets.uri import parse_uri

from rune_master.step.barrier import StepBarrier
from rune_master.step.space_endpoint import CLOSE_MALFORMED, SpaceEndpoint
from runespace import barrier_client
from runespace.barrier_client import (
    BarrierClient,
    ConfigRefused,
    ExperimentStopped,
    SpaceIdentity,
    fetch_config,
)
from runespace.protocol import (
    PROTOCOL_HEADER,
    PROTOCOL_VERSION,
    ProtocolMismatch,
    SpaceConfig,
    WorldReport,
)

SPACES = ("mm", "rb01", "rb02")


class _Run:
    def __init__(self) -> None:
        self.barrier = StepBarrier(SPACES)
        self.ready = asyncio.Event()
        self.tokens = {s: f"tok-{s}" for s in SPACES}

    def config_for(self, space: str) -> SpaceConfig:
        return SpaceConfig(experiment="e1", space=space, kind="robot", step_s=0.25,
                           directory=[], scenario={"name": "t"})


class Master:
    """An event loop in a thread serving the endpoint; call into it with :meth:`call`."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.run = self.call(self._make_run)
        lookup = {t: (self.run, s) for s, t in self.run.tokens.items()}.get
        self.server = self.call(lambda: SpaceEndpoint(lookup).serve("127.0.0.1", 0))
        self.port = self.server.sockets[0].getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"

    @staticmethod
    async def _make_run() -> _Run:
        return _Run()

    def call(self, make_coro, timeout: float = 10.0):
        return asyncio.run_coroutine_threadsafe(make_coro(), self.loop).result(timeout)

    def me(self, space: str) -> SpaceIdentity:
        return SpaceIdentity(self.url, space, f"tok-{space}")

    def close(self) -> None:
        async def close_server() -> None:
            self.server.close()
            await self.server.wait_closed()

        self.call(close_server)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


@pytest.fixture()
def master() -> Iterator[Master]:
    m = Master()
    yield m
    m.close()


async def _step(run: _Run, k: int, t: float):
    gathered = await run.barrier.gather(k, 5.0)
    run.barrier.release(k, t, 0.25)
    return gathered


def test_config_needs_a_space_token_and_waits_for_ready(master: Master) -> None:
    assert httpx.get(f"{master.url}/v1/spaces/self").status_code == 401
    bad = httpx.get(f"{master.url}/v1/spaces/self", headers={"Authorization": "Bearer nope"})
    assert bad.status_code == 401 and "unknown space token" in bad.text
    assert httpx.get(f"{master.url}/v1/nowhere", headers=master.me("mm").headers
                     ).status_code == 404
    with ThreadPoolExecutor(1) as pool:
        pending = pool.submit(fetch_config, master.me("rb01"))
        with pytest.raises(TimeoutError):
            pending.result(0.3)  # not before every space is up
        master.loop.call_soon_threadsafe(master.run.ready.set)
        config = pending.result(5)
    assert config.space == "rb01" and config.step_s == 0.25
    with pytest.raises(ConfigRefused, match="401"):
        fetch_config(SpaceIdentity(master.url, "rb01", "nope"))


def _world(space: str, k: int) -> WorldReport:
    """A report that says which space made it at which step."""
    return WorldReport(positions={space: (float(k), 0.0)}, collisions=k + 1)


def test_a_round_releases_every_space_with_t_k(master: Master) -> None:
    steps = 5

    def space(name: str) -> list[float]:
        seen = []
        with BarrierClient(master.me(name)) as client:
            for k in range(steps):
                seen.append(client.arrive(k, _world(name, k)).t)
            with pytest.raises(ExperimentStopped):
                client.arrive(steps)
        return seen

    with ThreadPoolExecutor(len(SPACES)) as pool:
        spaces = [pool.submit(space, s) for s in SPACES]
        for k in range(steps):
            gathered = master.call(lambda k=k: _step(master.run, k, k * 0.25))
            assert set(gathered.reports) == set(SPACES)
            assert gathered.reports["rb02"] == _world("rb02", k)
            assert not master.run.barrier.failed

        async def stop_after_all_arrived() -> None:
            await master.run.barrier.gather(steps, 5.0)
            master.run.barrier.stop("over")

        master.call(stop_after_all_arrived)
        for done in spaces:
            assert done.result(10) == [k * 0.25 for k in range(steps)]


def test_stop_ends_every_space_and_is_no_failure(master: Master) -> None:
    def space(name: str) -> str:
        with BarrierClient(master.me(name)) as client:
            client.arrive(0)
            with pytest.raises(ExperimentStopped) as stopped:
                client.arrive(1)
            return str(stopped.value)

    with ThreadPoolExecutor(len(SPACES)) as pool:
        spaces = [pool.submit(space, s) for s in SPACES]
        master.call(lambda: _step(master.run, 0, 0.0))

        async def stop_after_all_arrived() -> None:
            await master.run.barrier.gather(1, 5.0)
            master.run.barrier.stop("time limit reached")

        master.call(stop_after_all_arrived)
        assert [s.result(10) for s in spaces] == ["time limit reached"] * len(SPACES)
    assert not master.run.barrier.failed


def test_a_wrong_token_cannot_open_the_barrier(master: Master) -> None:
    with pytest.raises(ConnectionError, match=r"refused.*401"):
        BarrierClient(SpaceIdentity(master.url, "rb01", "stolen"))


def test_a_space_that_disconnects_is_failed_and_the_rest_go_on(master: Master) -> None:
    with BarrierClient(master.me("mm")) as mm, BarrierClient(master.me("rb01")) as rb01:
        BarrierClient(master.me("rb02")).close()
        with ThreadPoolExecutor(2) as pool:
            arrivals = [pool.submit(c.arrive, 0) for c in (mm, rb01)]
            gathered = master.call(lambda: _step(master.run, 0, 0.0))
            assert [a.result(5).step for a in arrivals] == [0, 0]
        assert set(gathered.reports) == {"mm", "rb01"}
        assert master.run.barrier.failed == {"rb02": "connection closed"}


def test_a_malformed_arrival_closes_with_4400_and_fails_the_space(master: Master) -> None:
    """Spoken with the library's own protocol object, since BarrierClient cannot send junk."""
    protocol = ClientProtocol(parse_uri(f"ws://127.0.0.1:{master.port}/v1/spaces/barrier"))
    request = protocol.connect()
    request.headers.update(master.me("rb01").headers)
    protocol.send_request(request)
    with socket.create_connection(("127.0.0.1", master.port), timeout=5) as sock:
        sock.sendall(b"".join(protocol.data_to_send()))
        protocol.receive_data(sock.recv(4096))
        protocol.send_text(b'{"type": "arrive", "step": -1}')
        sock.sendall(b"".join(protocol.data_to_send()))
        received: list[Frame] = []
        while not any(f.opcode is Opcode.CLOSE for f in received):
            data = sock.recv(4096)
            if not data:
                break
            protocol.receive_data(data)
            received += [e for e in protocol.events_received() if isinstance(e, Frame)]
    assert protocol.close_rcvd is not None and protocol.close_rcvd.code == CLOSE_MALFORMED
    why = ("sent a malformed arrival '{\"type\": \"arrive\", \"step\": -1}': step: Input "
           "should be greater than or equal to 0; expected {\"type\": \"arrive\", \"step\": k, "
           "\"report\": null}")
    assert master.run.barrier.failed["rb01"] == why
    assert protocol.close_rcvd.reason == why.encode()[:120].decode(errors="ignore")


def test_run_steps_carries_each_report_to_the_next_barrier_and_logs_the_stop(
        master: Master, tmp_path) -> None:
    """The loop every space's ``__main__`` runs (runespace.startup.run_steps)."""
    import json

    from runespace.logs import JsonlLog
    from runespace.startup import run_steps

    log = JsonlLog(tmp_path / "rb01.jsonl")
    master.run.barrier = StepBarrier(["rb01"])  # this space alone
    with ThreadPoolExecutor(1) as pool:
        done = pool.submit(run_steps, master.me("rb01"), log, _world("rb01", -1),
                           lambda release: _world("rb01", release.step),
                           lambda: {"note": "bye"})
        seen = []
        for k in range(3):
            gathered = master.call(lambda k=k: master.run.barrier.gather(k, 5.0))
            seen.append(gathered.reports["rb01"].collisions)
            master.loop.call_soon_threadsafe(master.run.barrier.release, k, k * 0.25, 0.25)
        master.loop.call_soon_threadsafe(master.run.barrier.stop, "over")
        assert done.result(5) == 3
    log.close()
    assert seen == [0, 1, 2]  # the first report, then what each step made
    last = json.loads((tmp_path / "rb01.jsonl").read_text().splitlines()[-1])
    assert last["event"] == "stopped" and last["step"] == 3 and last["note"] == "bye"


def _raw_request(port: int, authorization: bytes | None) -> tuple[int, list[bytes]]:
    """One HTTP request written byte for byte (a client library would refuse some of these
    headers): the status and the header lines of the answer."""
    head = b"GET /v1/spaces/self HTTP/1.1\r\nHost: 127.0.0.1\r\nRune-Protocol: 1\r\n"
    if authorization is not None:
        head += b"Authorization: " + authorization + b"\r\n"
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(head + b"\r\n")
        answer = b""
        while b"\r\n\r\n" not in answer:
            chunk = s.recv(4096)
            if not chunk:
                break
            answer += chunk
    status_line, *headers = answer.split(b"\r\n\r\n", 1)[0].split(b"\r\n")
    return int(status_line.split()[1]), headers


@pytest.mark.parametrize("authorization", [
    "Bearer tök-rb01".encode(), b"Bearer \xff\xfe", b"tok-rb01", b"Basic tok-rb01", b"Bearer",
    b"Bearer  ", None])
def test_only_a_bearer_header_of_printable_ascii_carries_a_token(master: Master,
                                                                  authorization) -> None:
    status, headers = _raw_request(master.port, authorization)
    assert status == 401
    types = [h for h in headers if h.lower().startswith(b"content-type:")]
    assert types == [b"Content-Type: text/plain; charset=utf-8"], headers
    # the endpoint is unharmed: the next space still gets its configuration
    master.loop.call_soon_threadsafe(master.run.ready.set)
    assert fetch_config(master.me("rb02")).space == "rb02"


def test_the_bearer_scheme_is_read_without_regard_to_case(master: Master) -> None:
    master.loop.call_soon_threadsafe(master.run.ready.set)
    status, headers = _raw_request(master.port, b"bearer tok-rb01")
    assert status == 200
    assert [h for h in headers if h.lower().startswith(b"content-type:")] == [
        b"Content-Type: application/json"]


# -- the protocol version (docs/spaces.md) -------------------------------------------------------
def test_both_sides_state_the_protocol_version(master: Master) -> None:
    master.loop.call_soon_threadsafe(master.run.ready.set)
    answer = httpx.get(f"{master.url}/v1/spaces/self", headers=master.me("rb01").headers)
    assert master.me("rb01").headers[PROTOCOL_HEADER] == str(PROTOCOL_VERSION)
    assert answer.status_code == 200 and answer.headers[PROTOCOL_HEADER] == str(PROTOCOL_VERSION)
    assert answer.json()["protocol"] == PROTOCOL_VERSION
    refused = httpx.get(f"{master.url}/v1/spaces/self", headers={"Authorization": "Bearer x"})
    assert refused.headers[PROTOCOL_HEADER] == str(PROTOCOL_VERSION)  # on every answer


def test_a_space_of_another_version_is_refused_at_its_config_once_ready_and_failed(
        master: Master, monkeypatch) -> None:
    monkeypatch.setattr(barrier_client, "PROTOCOL_VERSION", 2)  # this space speaks version 2
    with ThreadPoolExecutor(1) as pool:
        pending = pool.submit(fetch_config, master.me("rb01"))
        with pytest.raises(TimeoutError):
            pending.result(0.3)  # refused once the run is ready, not during bring-up
        assert not master.run.barrier.failed
        master.loop.call_soon_threadsafe(master.run.ready.set)
        with pytest.raises(ProtocolMismatch) as mismatch:
            pending.result(5)
    assert (mismatch.value.space, mismatch.value.master) == (2, 1)
    assert "the space speaks space protocol 2, the master 1" in str(mismatch.value)
    assert master.run.barrier.failed == {
        "rb01": "speaks space protocol 2; the master speaks 1 (header Rune-Protocol)"}
    assert "rb01" not in master.run.barrier.live  # the run goes on without it


@pytest.mark.parametrize(("header", "said"), [(None, "(none stated)"), ("1.0", "'1.0'"),
                                              ("0", "0")])
def test_a_barrier_handshake_of_another_version_is_refused_with_400(master: Master, header,
                                                                    said) -> None:
    protocol = ClientProtocol(parse_uri(f"ws://127.0.0.1:{master.port}/v1/spaces/barrier"))
    request = protocol.connect()
    request.headers["Authorization"] = "Bearer tok-rb02"
    if header is not None:
        request.headers[PROTOCOL_HEADER] = header
    protocol.send_request(request)
    with socket.create_connection(("127.0.0.1", master.port), timeout=5) as sock:
        sock.sendall(b"".join(protocol.data_to_send()))
        while not (events := protocol.events_received()):
            protocol.receive_data(sock.recv(4096))
    (response,) = events
    assert response.status_code == 400
    assert response.headers[PROTOCOL_HEADER] == "1"
    why = f"speaks space protocol {said}; the master speaks 1 (header Rune-Protocol)"
    assert response.body.decode() == f"space rb02 {why}: it is out of the run"
    assert master.run.barrier.failed == {"rb02": why}


def test_a_master_of_another_version_ends_the_barrier_client(master: Master, monkeypatch
                                                             ) -> None:
    monkeypatch.setattr(barrier_client, "PROTOCOL_VERSION", 3)
    with pytest.raises(ProtocolMismatch, match=r"space protocol 3, the master 1: 400 .*"
                       r"speaks space protocol 3; the master speaks 1"):
        BarrierClient(master.me("mm"))
    assert "mm" in master.run.barrier.failed


def test_a_refused_space_is_announced_once_at_the_next_gather(master: Master) -> None:
    """Failed between two gathers (as a refusal at the configuration is, before barrier 0):
    announced in the next gather's failed_now, once."""
    barrier = master.run.barrier
    master.loop.call_soon_threadsafe(barrier.disconnect, "rb02", "speaks space protocol 2")
    barrier.fail("rb01", "killed by fault f1", announced=True)  # its fault says so itself
    with BarrierClient(master.me("mm")) as mm, ThreadPoolExecutor(1) as pool:
        arrival = pool.submit(mm.arrive, 0)
        first = master.call(lambda: _step(master.run, 0, 0.0))
        arrival.result(5)
        arrival = pool.submit(mm.arrive, 1)
        second = master.call(lambda: _step(master.run, 1, 0.25))
        arrival.result(5)
    assert first.failed_now == {"rb02": "speaks space protocol 2"} and second.failed_now == {}


def test_a_space_refused_at_start_logs_both_versions_and_exits_1(tmp_path) -> None:
    from runespace.logs import read_jsonl
    from runespace.startup import PROTOCOL_MISMATCH_EXIT, start

    def fetch(me: SpaceIdentity) -> SpaceConfig:
        raise ProtocolMismatch(1, 2, "400 space rb01 speaks space protocol 1; the master "
                               "speaks 2")

    with pytest.raises(SystemExit) as ended:
        start(SpaceIdentity("http://127.0.0.1:1", "rb01", "t"), fetch=fetch, log_dir=tmp_path)
    assert ended.value.code == PROTOCOL_MISMATCH_EXIT == 1
    (line,) = read_jsonl(tmp_path / "rb01.jsonl")
    assert line["event"] == "protocol_mismatch"
    assert (line["space_protocol"], line["master_protocol"]) == (1, 2)
    assert "the space speaks space protocol 1, the master 2" in line["why"]
