"""The control API's port is bound before anything starts: a taken one is an error at once."""

from __future__ import annotations

import socket

import pytest

from rune_master.control.server import bind_control_port


def test_a_taken_port_is_an_error_naming_it_and_the_option():
    holder = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    holder.bind(("127.0.0.1", 0))
    holder.listen(1)
    port = holder.getsockname()[1]
    try:
        with pytest.raises(SystemExit) as e:
            bind_control_port(port)
        assert f"127.0.0.1:{port}" in str(e.value) and "--port" in str(e.value)
    finally:
        holder.close()


def test_a_free_port_is_bound_and_listening_on_localhost_only():
    sock = bind_control_port(0)
    try:
        host, port = sock.getsockname()
        assert host == "127.0.0.1" and port > 0
        with socket.create_connection((host, port), timeout=2):
            pass  # the kernel accepts into the backlog: it listens
    finally:
        sock.close()


@pytest.mark.parametrize("host", ["::1", "localhost", "127.0.0.1"])
def test_every_local_name_of_the_host_is_bound_in_its_own_family(host):
    sock = bind_control_port(0, host)
    try:
        address = sock.getsockname()
        assert address[0] in ("127.0.0.1", "::1")
        assert sock.family == (socket.AF_INET6 if ":" in address[0] else socket.AF_INET)
        with socket.create_connection(address[:2], timeout=2):
            pass
    finally:
        sock.close()


def test_a_name_that_does_not_resolve_is_an_error_naming_it():
    with pytest.raises(SystemExit, match=r"cannot listen on no-such-host\.invalid:0"):
        bind_control_port(0, "no-such-host.invalid")
