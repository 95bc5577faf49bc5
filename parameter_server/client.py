"""The worker side of the parameter-server protocol: ``ServerClient``, ``StatsClient``, backoff.

``ServerClient(endpoint, role, worker_id, timeout_s=10.0)`` talks to the server's ROUTER with a
DEALER socket (``linger=0``). Each call sends one request and waits at most ``timeout_s`` for
its reply; on a timeout it raises ``ServerTimeout`` (naming the endpoint) and rebuilds its
socket, the zguide "lazy pirate" pattern, so a late reply to the old request can never be taken
for the next one and a restarted server is reached again by the next call. A worker loop::

    with ServerClient("tcp://127.0.0.1:5555", "a3c", "a3c-0") as client:
        w = client.register({"pid": os.getpid()})            # WeightsReply(version, weights)
        while True:
            ...                                               # play, compute grads on w.version
            r = client.push(w.version, grads, frames, episodes)   # PushReply
            if r.weights is not None:
                w = r                                         # version, weights, trained_*

``push(..., want_weights=False)`` asks for an acknowledgement only (no 1.2 MB reply); the
reply's ``version`` says whether the worker is behind, and ``pull(version)`` fetches the weights
when it needs them. Weights returned by the client are writable numpy arrays the caller owns
(views of the received frame, which is this reply's alone, so no 1.2 MB copy is made;
``torch.from_numpy`` may share them). Gradients are packed
into one buffer (one copy, see ``protocol``) that is sent without a further copy. One client per
thread: a ZeroMQ socket must not be shared between threads.
``reconnect_backoff(attempt)`` gives the delay before a worker's next attempt after failures.

The client keeps the server ``epoch`` of the last weights it received and sends it with every
PUSH and PULL (see ``protocol``): after the server restarted, a push is refused as ``"epoch"``
and the next PULL brings the new server's weights and epoch. With ``keys``
(``security.ClientKeys``) the socket is a CURVE client; a server that refuses the key makes
the timeout say so.
"""
from __future__ import annotations

import dataclasses
import random
import time
from typing import Any, Iterable, Mapping

import numpy as np
import zmq

from parameter_server import protocol as P
from parameter_server.protocol import ProtocolError, PushReply, WeightsReply
from transport.security import AuthWatch, ClientKeys, secure_client_socket
from transport import check_endpoint, connect_socket

__all__ = ["ServerClient", "StatsClient", "ServerTimeout", "ServerError", "ProtocolError",
           "PushReply", "WeightsReply", "reconnect_backoff", "read_stats"]


class ServerTimeout(TimeoutError):
    """No reply from the server within the client's timeout."""


class ServerError(RuntimeError):
    """The server answered ERROR: it could not decode our request."""


def reconnect_backoff(attempt: int, base_s: float = 0.25, max_s: float = 8.0,
                      rng: random.Random | None = None) -> float:
    """Seconds to wait before retry number ``attempt`` (0-based): exponential, capped, jittered.

    Jitter (a factor in [0.5, 1.0]) keeps many workers that lost the same server from all
    knocking at the same instant when it comes back.
    """
    if attempt < 0:
        raise ValueError("attempt must be >= 0")
    delay = min(max_s, base_s * (2.0 ** min(attempt, 30)))
    return delay * (0.5 + 0.5 * (rng or random).random())


def _writable(weights: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Writable arrays the caller owns, so it may modify them or hand them to torch.from_numpy.

    The decoded arrays are read-only views of the received frame. That frame's memory belongs
    to this reply alone (a received ZeroMQ message is the receiver's to change, and the views
    keep it alive), so writable views of it do, without copying 1.2 MB; memory that is not
    writable (a frame received as bytes) is copied once, flat, the tensors views into it."""
    out: dict[str, np.ndarray] = {}
    for name, arr in weights.items():
        view = arr.view()
        try:
            view.flags.writeable = True
        except ValueError:
            return _copied(weights)
        out[name] = view
    return out


def _copied(weights: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    if not weights:
        return {}
    layout = P.layout_of_shapes(tuple((name, arr.shape) for name, arr in weights.items()))
    return layout.views(np.concatenate([np.ravel(arr) for arr in weights.values()]))


class ServerClient:
    """One worker's connection to the parameter server (DEALER, bounded waits, lazy pirate)."""

    def __init__(self, endpoint: str, role: str, worker_id: str, timeout_s: float = 10.0,
                 context: zmq.Context | None = None, keys: ClientKeys | None = None) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout must be positive, got {timeout_s}")
        # Validate role and id now rather than on the first send.
        P._request_header(0, role, worker_id)
        self.endpoint = endpoint
        self.role = role
        self.worker_id = worker_id
        self.timeout_s = float(timeout_s)
        self.keys = keys
        self.epoch = 0
        """The server epoch of the last weights received (0: none yet)."""
        self._ctx = context or zmq.Context.instance()
        check_endpoint(endpoint, bind=False, what="parameter server endpoint")
        self._seq = 0
        self._spec: P.TensorLayout | None = None
        self._sock: zmq.Socket | None = None
        self._watch: AuthWatch | None = None
        self._connect()

    # -- socket lifecycle -----------------------------------------------------------------

    def _connect(self) -> None:
        self._sock, self._watch = _client_socket(self._ctx, zmq.DEALER, self.endpoint,
                                                 self.timeout_s, self.keys)

    def _reset(self) -> str:
        """A fresh socket; returns why the old one got nowhere, when its handshake says."""
        why = _close(self._sock, self._watch)
        self._connect()
        return why

    def close(self) -> None:
        """Close the socket (pending messages are dropped: linger=0)."""
        _close(self._sock, self._watch)
        self._sock, self._watch = None, None

    def __enter__(self) -> "ServerClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- request / reply ------------------------------------------------------------------

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _request(self, seq: int, frames: list[Any]) -> P.Reply:
        if self._sock is None:
            raise RuntimeError("ServerClient is closed")
        try:
            self._sock.send_multipart(frames, copy=False)
        except zmq.Again as exc:
            why = self._reset()
            raise ServerTimeout(f"could not send to the parameter server at {self.endpoint} "
                                f"within {self.timeout_s:.1f} s{why}") from exc
        deadline = time.monotonic() + self.timeout_s
        while True:
            left_ms = int(max(0.0, deadline - time.monotonic()) * 1000)
            if left_ms <= 0 or not self._sock.poll(left_ms, zmq.POLLIN):
                why = self._reset()
                raise ServerTimeout(f"no reply from the parameter server at {self.endpoint} "
                                    f"within {self.timeout_s:.1f} s{why}")
            reply = P.decode_reply(self._sock.recv_multipart(copy=False), self._spec)
            if reply.seq == seq:
                break
            # A reply to an earlier request that outlived its own wait: drop it.
        if isinstance(reply, P.ErrorReply):
            raise ServerError(f"parameter server at {self.endpoint} refused the request: "
                              f"{reply.reason}")
        return reply

    def _unexpected(self, reply: P.Reply, wanted: str) -> ProtocolError:
        return ProtocolError(f"expected {wanted} from {self.endpoint}, got {type(reply).__name__}")

    def register(self, meta: Mapping[str, Any] | None = None,
                 have_version: int = -1) -> WeightsReply:
        """HELLO: announce role and id; returns the current version and weights.

        The weights' names and shapes become the spec every later reply must match.
        """
        seq = self._next_seq()
        reply = self._request(seq, P.encode_hello(seq, self.role, self.worker_id, have_version,
                                                  meta))
        if not isinstance(reply, WeightsReply):
            raise self._unexpected(reply, "WELCOME")
        self._spec = P.TensorLayout(P.spec_of(reply.weights).items())
        self.epoch = reply.epoch
        return dataclasses.replace(reply, weights=_writable(reply.weights))

    def push(self, base_version: int, grads: P.Tensors, frames: int = 0,
             episodes: Iterable[Mapping[str, Any]] = (), want_weights: bool = True
             ) -> PushReply:
        """PUSH gradients computed on ``base_version``; the new weights come back when the
        pusher is behind, unless ``want_weights=False`` (then only the outcome and version)."""
        seq = self._next_seq()
        reply = self._request(seq, P.encode_push(seq, self.role, self.worker_id, base_version,
                                                 grads, frames, episodes, want_weights,
                                                 self.epoch))
        if not isinstance(reply, PushReply):
            raise self._unexpected(reply, "PUSH_REPLY")
        weights = None
        if reply.weights is not None:
            weights = _writable(reply.weights)
            self.epoch = reply.epoch
        return dataclasses.replace(reply, weights=weights)

    def pull(self, have_version: int) -> WeightsReply | None:
        """PULL: the weights if the server's version differs from ``have_version``, else None."""
        seq = self._next_seq()
        reply = self._request(seq, P.encode_pull(seq, self.role, self.worker_id, have_version,
                                                 self.epoch))
        if isinstance(reply, P.UpToDate):
            return None
        if not isinstance(reply, WeightsReply):
            raise self._unexpected(reply, "WEIGHTS or UP_TO_DATE")
        self.epoch = reply.epoch
        return dataclasses.replace(reply, weights=_writable(reply.weights))

    def heartbeat(self) -> int:
        """HEARTBEAT; returns the server's current version."""
        seq = self._next_seq()
        reply = self._request(seq, P.encode_heartbeat(seq, self.role, self.worker_id))
        if not isinstance(reply, P.Ack):
            raise self._unexpected(reply, "ACK")
        return reply.version

    def report(self, episodes: Iterable[Mapping[str, Any]], frames: int = 0) -> int:
        """REPORT episode stats without a gradient; returns the server's current version."""
        seq = self._next_seq()
        reply = self._request(seq, P.encode_report(seq, self.role, self.worker_id, episodes,
                                                   frames))
        if not isinstance(reply, P.Ack):
            raise self._unexpected(reply, "ACK")
        return reply.version


class StatsClient:
    """Reads JSON snapshots from the server's stats socket (REQ, bounded waits, lazy pirate)."""

    def __init__(self, endpoint: str, timeout_s: float = 5.0,
                 context: zmq.Context | None = None, keys: ClientKeys | None = None) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout must be positive, got {timeout_s}")
        check_endpoint(endpoint, bind=False, what="stats endpoint")
        self.endpoint = endpoint
        self.timeout_s = float(timeout_s)
        self.keys = keys
        self._ctx = context or zmq.Context.instance()
        self._sock: zmq.Socket | None = None
        self._watch: AuthWatch | None = None
        self._connect()

    def _connect(self) -> None:
        self._sock, self._watch = _client_socket(self._ctx, zmq.REQ, self.endpoint,
                                                 self.timeout_s, self.keys)

    def snapshot(self) -> dict[str, Any]:
        """One snapshot; raises ServerTimeout when the stats socket does not answer in time."""
        if self._sock is None:
            raise RuntimeError("StatsClient is closed")
        try:
            self._sock.send_multipart(P.encode_stats_request())
            ready = self._sock.poll(int(self.timeout_s * 1000), zmq.POLLIN)
        except zmq.Again:
            ready = False
        if not ready:
            # A REQ socket that missed its reply is stuck in the wrong state: rebuild it.
            why = _close(self._sock, self._watch)
            self._connect()
            raise ServerTimeout(f"no stats from {self.endpoint} within {self.timeout_s:.1f} s"
                                f"{why}")
        return P.decode_stats_reply(self._sock.recv_multipart())

    def close(self) -> None:
        """Close the socket."""
        _close(self._sock, self._watch)
        self._sock, self._watch = None, None

    def __enter__(self) -> "StatsClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _client_socket(ctx: zmq.Context, kind: int, endpoint: str, timeout_s: float,
                   keys: ClientKeys | None) -> tuple[zmq.Socket, AuthWatch | None]:
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.SNDTIMEO, int(timeout_s * 1000))
    secure_client_socket(sock, keys)
    watch = AuthWatch(sock) if keys is not None else None
    connect_socket(sock, endpoint, "the endpoint")
    return sock, watch


def _close(sock: zmq.Socket | None, watch: AuthWatch | None) -> str:
    """Close a client socket; returns ``": <why>"`` when its handshake failed, else ``""``."""
    why = watch.check() if watch is not None else None
    if watch is not None:
        watch.close(sock)  # before the socket: see AuthWatch.close
    if sock is not None:
        sock.close(linger=0)
    return f": {why}" if why else ""


def read_stats(endpoint: str, timeout_s: float = 5.0,
               keys: ClientKeys | None = None) -> dict[str, Any]:
    """One snapshot from ``endpoint`` with a fresh socket."""
    with StatsClient(endpoint, timeout_s, keys=keys) as client:
        return client.snapshot()


def stats_endpoint_of(target: str) -> str:
    """A stats endpoint as given, or the one named in a run directory's ``server.json``;
    ``ValueError`` when the endpoint is malformed or that run's server has stopped."""
    import json
    import os
    import socket
    from pathlib import Path

    if "://" in target:
        return check_endpoint(target, bind=False, what="stats endpoint")
    info_path = Path(target) / "server.json"
    if not info_path.is_file():
        raise ValueError(f"{target} is neither an endpoint (tcp://HOST:PORT) nor a run "
                         f"directory with a server.json")
    try:
        info = json.loads(info_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{info_path} is not readable JSON: {exc}") from None
    if not isinstance(info, dict):
        raise ValueError(f"{info_path} is not a server description")
    if info.get("stopped_at") is not None:
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(info["stopped_at"])))
        raise ValueError(f"the server of {target} stopped at {when} (version "
                         f"{info.get('version')}); nothing is serving stats there")
    pid = info.get("pid")
    if info.get("host") == socket.gethostname() and isinstance(pid, int) and pid > 0:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            raise ValueError(f"the server of {target} (pid {pid}) is not running: it "
                             f"ended without marking {info_path} stopped (killed?)") from None
        except PermissionError:
            pass  # another user's process: it exists
    endpoint = info.get("stats_endpoint")
    if not isinstance(endpoint, str):
        raise ValueError(f"{info_path} names no stats endpoint (server started without one)")
    return endpoint
