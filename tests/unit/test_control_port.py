"""The control API's port is bound before anything starts: a taken one is an error at once."""

from __future__ import annotations

import socket

import pytest

from rune_master.server import bind_control_port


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
