"""Counting what a listening socket refuses before any message reaches the application.

A junk TCP connection, a client that speaks no CURVE to a CURVE server, or a frame above
``zmq.MAXMSGSIZE`` never becomes a message: ZeroMQ drops the connection inside its I/O
thread. Its socket monitor (``zmq_socket_monitor``) still reports each step as an event, so
``ConnectionCounters`` reads those events (non-blocking, from the owner's loop) and keeps
counts that the owner shows in its stats:

- ``accepted``: TCP connections accepted;
- ``handshakes``: ZMTP handshakes completed (for a CURVE server, key accepted by ZAP too);
- ``handshake_failed``: by cause, ``protocol`` (not ZMTP, wrong mechanism, bad CURVE
  message), ``auth`` (ZAP refused the key), ``other`` (e.g. the peer went away mid-way);
- ``disconnected``: connections closed, for any reason (a peer that closes, one dropped for a
  frame above MAXMSGSIZE or a malformed frame);
- ``without_handshake``: ``accepted - handshakes``, the connections that did not (or not
  yet) complete a handshake, so junk shows even where libzmq reports it as a plain
  disconnect (libzmq's handshake events carry no connection id, so this is a difference of
  totals, not a per-connection account).
"""
from __future__ import annotations

from typing import Any

import zmq
from zmq.utils.monitor import recv_monitor_message

_EVENTS = (zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED | zmq.EVENT_HANDSHAKE_SUCCEEDED
           | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
           | zmq.EVENT_HANDSHAKE_FAILED_AUTH)
_FAILURES = {zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "protocol",
             zmq.EVENT_HANDSHAKE_FAILED_AUTH: "auth",
             zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "other"}
# Events read per drain: the owner's loop must get back to its real work.
_MAX_EVENTS_PER_DRAIN = 256


class ConnectionCounters:
    """The connection events of one socket, counted (see the module doc)."""

    def __init__(self, sock: zmq.Socket) -> None:
        self.monitor: zmq.Socket = sock.get_monitor_socket(_EVENTS)
        self.accepted = 0
        self.handshakes = 0
        self.disconnected = 0
        self.handshake_failed = {"protocol": 0, "auth": 0, "other": 0}
        self.unreadable = 0

    def drain(self) -> int:
        """Count the events waiting (at most a bounded number); returns how many."""
        n = 0
        while n < _MAX_EVENTS_PER_DRAIN:
            try:
                event = recv_monitor_message(self.monitor, flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            except (ValueError, KeyError, IndexError, TypeError):  # not a monitor message
                self.unreadable += 1
                n += 1
                continue
            n += 1
            self._count(event["event"])
        return n

    def _count(self, kind: int) -> None:
        if kind == zmq.EVENT_ACCEPTED:
            self.accepted += 1
        elif kind == zmq.EVENT_HANDSHAKE_SUCCEEDED:
            self.handshakes += 1
        elif kind in _FAILURES:
            self.handshake_failed[_FAILURES[kind]] += 1
        elif kind == zmq.EVENT_DISCONNECTED:
            self.disconnected += 1

    def as_dict(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "handshakes": self.handshakes,
                "handshake_failed": dict(self.handshake_failed),
                "disconnected": self.disconnected,
                "without_handshake": max(0, self.accepted - self.handshakes),
                "unreadable_events": self.unreadable}

    def close(self, sock: zmq.Socket | None = None) -> None:
        """Stop monitoring (``sock``: the monitored socket, when still open)."""
        if sock is not None and not sock.closed:
            try:
                sock.disable_monitor()
            except zmq.ZMQError:
                pass
        self.monitor.close(linger=0)
