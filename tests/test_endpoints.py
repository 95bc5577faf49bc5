"""Endpoints: one check (scheme, host, port) for every command that binds or connects, and one
clear line with a non-zero exit, never a ZMQError traceback, when binding fails."""
from __future__ import annotations

import socket

import pytest
import zmq
from click.testing import CliRunner

from cli import main
from transport import (BindError, EndpointError, bind_socket, check_endpoint, connect_socket,
                       same_address)


@pytest.mark.parametrize("text, bind", [
    ("tcp://127.0.0.1:5555", False), ("tcp://127.0.0.1:5555", True),
    ("tcp://localhost:1", False), ("tcp://0.0.0.0:65535", True), ("tcp://*:5555", True),
    ("tcp://127.0.0.1:*", True), ("tcp://*:*", True), ("tcp://[::1]:5555", False),
    ("tcp://lo:*", True), ("tcp://node-7.cluster.local:5555", False),
    ("ipc:///tmp/pi-a3c.sock", False), ("ipc://*", True), ("inproc://server", False),
])
def test_valid_endpoints_pass_unchanged(text, bind):
    assert check_endpoint(f"  {text} ", bind=bind) == text


@pytest.mark.parametrize("text, bind, message", [
    ("tcp://127.0.0.1:99999", True, "port 99999 is not in 1-65535"),
    ("tcp://127.0.0.1:0", True, "port 0 is not in 1-65535 (* binds any free port)"),
    ("tcp://127.0.0.1:-1", False, "is not a number"),
    ("tcp://127.0.0.1:http", False, "is not a number"),
    ("tcp://127.0.0.1", False, "needs tcp://HOST:PORT"),
    ("tcp://:5555", False, "needs tcp://HOST:PORT"),
    ("tcp://", False, "names no address"),
    ("garbage", True, "is not an endpoint (SCHEME://ADDRESS)"),
    ("", True, "is empty"),
    ("udp://127.0.0.1:5555", False, "scheme 'udp' is not one of tcp, ipc, inproc"),
    ("tcp://127.0.0.1:*", False, "port * (any free port) can only be bound"),
    ("tcp://*:5555", False, "host * (every interface) can only be bound"),
    ("ipc://*", False, "can only be bound"),
    ("tcp://300.1.1.1:5555", False, "'300.1.1.1' is not an IPv4 address"),
    ("tcp://::1:5555", False, "IPv6 address goes in brackets"),
    ("tcp://[::g]:5555", False, "is not an IPv6 address"),
    ("tcp://bad host:5555", False, "is not a host name"),
])
def test_invalid_endpoints_are_refused_with_the_reason(text, bind, message):
    with pytest.raises(EndpointError) as info:
        check_endpoint(text, bind=bind, what="--bind")
    assert message in str(info.value) and "--bind" in str(info.value)


def test_same_address_sees_wildcards_but_never_two_free_ports():
    assert same_address("tcp://127.0.0.1:5555", "tcp://127.0.0.1:5555")
    assert same_address("tcp://*:5555", "tcp://127.0.0.1:5555")
    assert same_address("tcp://127.0.0.1:5555", "tcp://0.0.0.0:5555")
    assert not same_address("tcp://127.0.0.1:5555", "tcp://127.0.0.1:5556")
    assert not same_address("tcp://127.0.0.1:*", "tcp://127.0.0.1:*")
    assert not same_address("ipc://*", "ipc://*")
    assert same_address("ipc:///tmp/a", "ipc:///tmp/a")


def _taken_port():
    """A port bound by a plain socket (listening) for the duration of a test."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    return s, s.getsockname()[1]


def test_bind_failures_are_one_line_naming_the_cause():
    ctx = zmq.Context.instance()
    holder, port = _taken_port()
    sock = ctx.socket(zmq.ROUTER)
    sock.setsockopt(zmq.LINGER, 0)
    try:
        with pytest.raises(BindError, match=f"cannot bind the server tcp://127.0.0.1:{port}: "
                                            f"the address is in use"):
            bind_socket(sock, f"tcp://127.0.0.1:{port}", "the server")
        # TEST-NET-1 (RFC 5737) is never an address of this host.
        with pytest.raises(BindError, match="not one of this host's"):
            bind_socket(sock, "tcp://192.0.2.1:5555", "the server")
        with pytest.raises(BindError, match="no interface or host of that name"):
            bind_socket(sock, "tcp://no-such-host.invalid:5555", "the server")
        with pytest.raises(EndpointError, match="port 99999"):
            bind_socket(sock, "tcp://127.0.0.1:99999", "the server")
        bound = bind_socket(sock, "tcp://127.0.0.1:*", "the server")
        assert bound.startswith("tcp://127.0.0.1:") and not bound.endswith(":*")
        other = ctx.socket(zmq.DEALER)
        other.setsockopt(zmq.LINGER, 0)
        with pytest.raises(EndpointError, match="can only be bound"):
            connect_socket(other, "tcp://127.0.0.1:*")
        connect_socket(other, bound)
        other.close(linger=0)
    finally:
        sock.close(linger=0)
        holder.close()


def _one_clear_line(result, code: int, *needles: str) -> None:
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output and "ZMQError" not in result.output
    for needle in needles:
        assert needle in result.output, result.output


def test_server_command_refuses_bad_endpoints_before_binding(tmp_path):
    # 99999 used to bind port 34463 (99999 mod 65536) without a word.
    run = CliRunner().invoke
    args = ["server", "--run-dir", str(tmp_path / "r"), "--duration", "1s", "--quiet"]
    _one_clear_line(run(main, [*args, "--bind", "tcp://127.0.0.1:99999"]), 2, "port 99999")
    _one_clear_line(run(main, [*args, "--bind", "garbage"]), 2, "not an endpoint")
    _one_clear_line(run(main, [*args, "--stats-bind", "tcp://127.0.0.1:0"]), 2, "port 0")
    _one_clear_line(run(main, [*args, "--bind", "tcp://127.0.0.1:7001", "--stats-bind",
                               "tcp://127.0.0.1:7001"]), 1, "own port")
    _one_clear_line(run(main, [*args, "--insecure", "--bind", "tcp://192.0.2.1:7001"]), 1,
                    "cannot bind the server endpoint tcp://192.0.2.1:7001",
                    "not one of this host's")
    holder, port = _taken_port()
    try:
        _one_clear_line(run(main, [*args, "--bind", f"tcp://127.0.0.1:{port}"]), 1,
                        "address is in use")
        _one_clear_line(run(main, [*args, "--bind", "tcp://127.0.0.1:*", "--stats-bind",
                                   f"tcp://127.0.0.1:{port}"]), 1,
                        f"cannot bind the stats endpoint tcp://127.0.0.1:{port}")
    finally:
        holder.close()


def test_worker_stats_and_planner_commands_check_their_endpoints():
    run = CliRunner().invoke
    _one_clear_line(run(main, ["worker", "--server", "garbage"]), 2, "not an endpoint")
    _one_clear_line(run(main, ["worker", "--server", "tcp://*:5555"]), 2, "can only be bound")
    _one_clear_line(run(main, ["stats", "--timeout", "-1"]), 2, "--timeout")
    _one_clear_line(run(main, ["stats", "--connect", "tcp://127.0.0.1:99999"]), 1,
                    "port 99999")
    _one_clear_line(run(main, ["planner", "--bind", "tcp://127.0.0.1:99999"]), 2,
                    "port 99999")
    _one_clear_line(run(main, ["train", "--planner", "tcp://127.0.0.1:*"]), 1,
                    "can only be bound")


def test_planner_on_a_port_in_use_says_so_at_once(capfd):
    # It used to wait for a bind that had already failed, say "did not bind within 30 s",
    # and leave a cut-off "Exception in thread" on stderr; the cause was never shown.
    import time

    holder, port = _taken_port()
    try:
        start = time.monotonic()
        result = CliRunner().invoke(main, ["planner", "--bind", f"tcp://127.0.0.1:{port}"])
        took = time.monotonic() - start
    finally:
        holder.close()
    _one_clear_line(result, 1, f"cannot bind the planner service endpoint "
                               f"tcp://127.0.0.1:{port}: the address is in use")
    assert "within 30 s" not in result.output and took < 10
    assert "Exception in thread" not in capfd.readouterr().err
