"""Counting what a listening socket refuses before any message reaches the application.

A junk TCP connection, a client that speaks no CURVE to a CURVE server, or a frame above
``zmq.MAXMSGSIZE`` never becomes a message: ZeroMQ drops the connection inside its I/O
thread. Its socket monitor (``zmq_socket_monitor``) still reports each step as an event, so
``ConnectionCounters`` reads those events and keeps counts that the owner shows in its stats:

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

The events are read by a daemon thread of their own, not by the owner's loop: libzmq's I/O
thread sends every event with a blocking send, so a reader that falls behind by the monitor's
high-water mark (a flood of junk connections while the owner writes a checkpoint) would stop
that I/O thread, and every socket of the context with it. The thread owns the monitor socket
and closes it when ``close`` has stopped the monitoring (libzmq's last event,
``EVENT_MONITOR_STOPPED``). The counters are plain integers written by that thread only.
"""
from __future__ import annotations

import threading
from typing import Any

import zmq
from zmq.utils.monitor import recv_monitor_message

_EVENTS = (zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED | zmq.EVENT_HANDSHAKE_SUCCEEDED
           | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
           | zmq.EVENT_HANDSHAKE_FAILED_AUTH | zmq.EVENT_MONITOR_STOPPED)
"""The events read. ``EVENT_MONITOR_STOPPED`` must be among them: libzmq sends the stop
event only to a monitor that asked for it, and without it every ``close`` waited out
`STOP_TIMEOUT_S` (5 s a socket: 10 s on every server's stop)."""
_FAILURES = {zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "protocol",
             zmq.EVENT_HANDSHAKE_FAILED_AUTH: "auth",
             zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "other"}
_POLL_MS = 200
"""How often the reader looks at its stop flag while no event comes."""
STOP_TIMEOUT_S = 5.0
"""Bound on the wait for the reader to see the monitor stop and exit."""


class ConnectionCounters:
    """The connection events of one socket, counted by a reader thread (see the module doc).
    Make it before the socket is used from another thread; ``close`` it before the socket."""

    def __init__(self, sock: zmq.Socket, name: str = "monitor") -> None:
        self._monitor: zmq.Socket = sock.get_monitor_socket(_EVENTS)
        self.accepted = 0
        self.handshakes = 0
        self.disconnected = 0
        self.handshake_failed = {"protocol": 0, "auth": 0, "other": 0}
        self.unreadable = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name=f"{name}-events", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        monitor = self._monitor
        try:
            while not self._stop.is_set():
                if not monitor.poll(_POLL_MS, zmq.POLLIN):
                    continue
                try:
                    event = recv_monitor_message(monitor)
                except (ValueError, KeyError, IndexError, TypeError):  # not a monitor message
                    self.unreadable += 1
                    continue
                if event["event"] == zmq.EVENT_MONITOR_STOPPED:
                    break
                self._count(event["event"])
        except zmq.ZMQError:  # the context is being terminated
            pass
        finally:
            monitor.close(linger=0)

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
        """Stop monitoring ``sock`` (the monitored socket, still open) and wait, bounded,
        for the reader to count what was left and close the monitor socket."""
        if sock is not None and not sock.closed:
            try:
                sock.disable_monitor()  # libzmq then sends EVENT_MONITOR_STOPPED
            except zmq.ZMQError:
                self._stop.set()
        else:
            self._stop.set()
        self._thread.join(STOP_TIMEOUT_S)
        if self._thread.is_alive():  # no stop event came: the flag ends it within _POLL_MS
            self._stop.set()
            self._thread.join(STOP_TIMEOUT_S)
