"""ZeroMQ endpoints: one check for every command and service that binds or connects.

``check_endpoint("tcp://127.0.0.1:5555", bind=False)`` returns the endpoint or raises
`EndpointError` (a ``ValueError``) with one line that says what is wrong. ZeroMQ itself is
lenient in ways that hide mistakes: ``tcp://127.0.0.1:99999`` binds port 34463 (the number
is taken modulo 65536) and port 0 binds a random port, so both are refused here.

Accepted forms::

    tcp://HOST:PORT     HOST: a name, an IPv4 address, [an IPv6 address], or * (bind only:
                        every interface); PORT: 1-65535, or * (bind only: a free port)
    ipc://PATH          a Unix socket (ipc://* binds a fresh one, bind only)
    inproc://NAME       inside one process (tests, one-process runs)

`bind_socket` and `connect_socket` check the endpoint, then call ZeroMQ, and turn its error
numbers into one line naming the endpoint and the likely cause (`BindError`, an
``OSError``), instead of a raw ``ZMQError`` traceback.
"""
from __future__ import annotations

import errno
import ipaddress
import re
from dataclasses import dataclass
from typing import Any

SCHEMES = ("tcp", "ipc", "inproc")
_HOSTNAME = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9_.-]{0,252})$")
EXAMPLES = "tcp://127.0.0.1:5555, tcp://0.0.0.0:5555, tcp://127.0.0.1:* or ipc:///tmp/x.sock"


class EndpointError(ValueError):
    """An endpoint that is not one this project binds or connects to; the text says why."""


class BindError(OSError):
    """ZeroMQ refused to bind (or connect) a checked endpoint; the text names the cause."""


@dataclass(frozen=True)
class Endpoint:
    """A checked endpoint: ``scheme`` and, for tcp, ``host`` and ``port`` (None for ``*``)."""

    text: str
    scheme: str
    host: str = ""
    port: int | None = None

    @property
    def ipv6(self) -> bool:
        return self.scheme == "tcp" and self.host.startswith("[")


def parse_endpoint(text: Any, bind: bool, what: str = "endpoint") -> Endpoint:
    """The checked `Endpoint` of ``text``; ``bind`` allows the ``*`` wildcards."""
    if not isinstance(text, str) or not text.strip():
        raise EndpointError(f"{what} is empty; give e.g. {EXAMPLES}")
    text = text.strip()
    scheme, sep, rest = text.partition("://")
    if not sep:
        raise EndpointError(f"{what} {text!r} is not an endpoint (SCHEME://ADDRESS); give e.g. "
                            f"{EXAMPLES}")
    if scheme not in SCHEMES:
        raise EndpointError(f"{what} {text!r}: scheme {scheme!r} is not one of "
                            f"{', '.join(SCHEMES)}")
    if not rest:
        raise EndpointError(f"{what} {text!r} names no address after {scheme}://")
    if scheme == "inproc":
        return Endpoint(text, scheme)
    if scheme == "ipc":
        if rest == "*" and not bind:
            raise EndpointError(f"{what} {text!r}: ipc://* (a fresh socket) can only be bound; "
                                f"connect to the path the binding side printed")
        return Endpoint(text, scheme)
    host, colon, port_text = rest.rpartition(":")
    if not colon or not host:
        raise EndpointError(f"{what} {text!r} needs tcp://HOST:PORT")
    host = _check_host(host, bind, what, text)
    if port_text == "*":
        if not bind:
            raise EndpointError(f"{what} {text!r}: port * (any free port) can only be bound; "
                                f"connect to the port the server printed")
        return Endpoint(text, scheme, host, None)
    if not port_text.isdigit():
        raise EndpointError(f"{what} {text!r}: port {port_text!r} is not a number "
                            f"(1-65535{', or * for any free port' if bind else ''})")
    port = int(port_text)
    if not 1 <= port <= 65535:
        hint = " (* binds any free port)" if bind else ""
        raise EndpointError(f"{what} {text!r}: port {port} is not in 1-65535{hint}")
    return Endpoint(text, scheme, host, port)


def _check_host(host: str, bind: bool, what: str, text: str) -> str:
    if host == "*":
        if not bind:
            raise EndpointError(f"{what} {text!r}: host * (every interface) can only be bound; "
                                f"connect to a host name or address")
        return host
    if host.startswith("["):
        if not host.endswith("]"):
            raise EndpointError(f"{what} {text!r}: an IPv6 address goes in brackets, "
                                f"tcp://[::1]:PORT")
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise EndpointError(f"{what} {text!r}: {host[1:-1]!r} is not an IPv6 "
                                f"address") from None
        return host
    if re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise EndpointError(f"{what} {text!r}: {host!r} is not an IPv4 address") from None
        return host
    if ":" in host:
        raise EndpointError(f"{what} {text!r}: an IPv6 address goes in brackets, "
                            f"tcp://[::1]:PORT")
    if not _HOSTNAME.match(host):
        raise EndpointError(f"{what} {text!r}: {host!r} is not a host name, address or "
                            f"interface")
    return host


def check_endpoint(text: Any, bind: bool, what: str = "endpoint") -> str:
    """``text`` (stripped) when it is a valid endpoint to bind (``bind=True``) or connect
    to, else `EndpointError`."""
    return parse_endpoint(text, bind, what).text


def same_address(a: str, b: str) -> bool:
    """Whether two bind endpoints would claim the same address (``*`` ports never do)."""
    ea, eb = parse_endpoint(a, True), parse_endpoint(b, True)
    if ea.scheme != eb.scheme:
        return False
    if ea.scheme != "tcp":
        return ea.text == eb.text and not ea.text.endswith("://*")
    if ea.port is None or eb.port is None or ea.port != eb.port:
        return False
    wildcard = ("*", "0.0.0.0", "[::]")
    return ea.host == eb.host or ea.host in wildcard or eb.host in wildcard


_CAUSES = {
    errno.EADDRINUSE: "the address is in use (another process, or another socket of this "
                      "one, is bound there)",
    errno.EADDRNOTAVAIL: "that address is not one of this host's",
    errno.ENODEV: "no interface or host of that name here",
    errno.EACCES: "permission denied (ports below 1024 need privileges)",
    errno.ENOENT: "the directory of the ipc path does not exist",
    errno.EINVAL: "ZeroMQ refused the address as invalid",
}


def _failure(action: str, what: str, endpoint: str, exc: Any) -> BindError:
    cause = _CAUSES.get(getattr(exc, "errno", None), str(exc))
    return BindError(getattr(exc, "errno", None) or 0,
                     f"cannot {action} {what} {endpoint}: {cause}")


def bind_socket(sock: Any, endpoint: str, what: str = "endpoint") -> str:
    """Check ``endpoint``, bind ``sock`` to it and return the bound endpoint (the port
    chosen for ``*``); raises `EndpointError` or `BindError` with one clear line."""
    import zmq

    _attach(sock, endpoint, what, bind=True)
    return sock.getsockopt_string(zmq.LAST_ENDPOINT)


def connect_socket(sock: Any, endpoint: str, what: str = "endpoint") -> str:
    """Check ``endpoint`` and connect ``sock`` to it (ZeroMQ connects in the background: a
    peer that is not there yet is waited for by the caller's bounded receive)."""
    return _attach(sock, endpoint, what, bind=False)


def _attach(sock: Any, endpoint: str, what: str, bind: bool) -> str:
    """Bind or connect ``sock`` to the checked ``endpoint`` (IPv6 switched on for an IPv6
    address); returns the endpoint as given to ZeroMQ."""
    import zmq

    ep = parse_endpoint(endpoint, bind, what)
    if ep.ipv6:
        sock.setsockopt(zmq.IPV6, 1)
    try:
        (sock.bind if bind else sock.connect)(ep.text)
    except zmq.ZMQError as exc:
        raise _failure("bind" if bind else "connect", what, ep.text, exc) from None
    return ep.text
