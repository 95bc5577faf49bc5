"""`PlannerClient`: what a demonstrator worker calls to plan a move, over the service or
in-process when no endpoint is given (the local fallback, same results for the same seed)."""
from __future__ import annotations

import itertools
import time
from typing import Any, Sequence

import numpy as np

from env.state import State

from transport import check_endpoint, connect_socket

from . import wire
from .mcts import search
from .settings import MCTSConfig, PolicyFn, SearchResult

# Extra wait for the service's own deadline error after the deadline itself.
_GRACE_S = 0.25
DEFAULT_WINDOW = 8
"""Requests `PlannerClient.plan_many` keeps in flight (the service's per-client limit is
larger: `planner_service.service.DEFAULT_MAX_IN_FLIGHT`)."""


class PlannerError(RuntimeError):
    """The planner refused or failed a request; ``code`` is one of `wire.ERROR_CODES`."""

    def __init__(self, code: str, reason: str) -> None:
        super().__init__(f"{code}: {reason}")
        self.code = code
        self.reason = reason


class PlannerTimeout(PlannerError):
    """No result in time: the deadline passed, or the service did not answer."""

    def __init__(self, reason: str) -> None:
        super().__init__(wire.DEADLINE, reason)


class PlannerClient:
    """Plans moves with ``settings``; with ``endpoint=None`` it searches in this process.

    ``timeout_s`` bounds every wait for the service; ``plan``'s ``deadline_s`` (default
    ``timeout_s``) is the time the caller grants one move. A seeded ``settings.seed`` makes
    the sequence of plans reproducible, remote or local: each request carries a seed drawn
    from the client's generator. ``policy_fn`` (for ``rollout_policy='policy'``) only works
    in-process, since the network lives with the caller."""

    def __init__(self, endpoint: str | None = None, timeout_s: float = 10.0,
                 settings: MCTSConfig = MCTSConfig(), policy_fn: PolicyFn | None = None,
                 as_json: bool = False, keys: Any = None) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        if endpoint is not None and settings.rollout_policy == "policy":
            raise ValueError("rollout_policy 'policy' needs the actor network in this process: "
                             "use endpoint=None")
        if endpoint is not None and settings.leaf_value:
            raise ValueError("leaf_value needs the critic network in this process: use "
                             "endpoint=None")
        if endpoint is not None:
            check_endpoint(endpoint, bind=False, what="planner service endpoint")
        self.endpoint = endpoint
        self.timeout_s = float(timeout_s)
        self.settings = settings
        self.policy_fn = policy_fn
        self.as_json = as_json
        self.keys = keys
        """``transport.security.ClientKeys`` for a service with CURVE, else None."""
        self._watch: Any = None
        self._rng = np.random.default_rng(settings.seed)
        self._ids = itertools.count(1)
        self._settings_wire = wire.wire_settings(settings)
        self._context = None
        self._socket = None
        if endpoint is not None:
            import zmq

            self._zmq = zmq
            self._context = zmq.Context()
            self._connect()

    def _connect(self) -> None:
        zmq = self._zmq
        self._socket = self._context.socket(zmq.DEALER)
        self._socket.setsockopt(zmq.LINGER, 0)
        if self.keys is not None:
            from transport.security import AuthWatch, secure_client_socket

            secure_client_socket(self._socket, self.keys)
            self._watch = AuthWatch(self._socket)
        connect_socket(self._socket, self.endpoint, "the planner service endpoint")

    def _disconnect(self) -> str:
        """Close the socket; returns ``" (why)"`` when its security handshake failed."""
        why = self._watch.check() if self._watch is not None else None
        if self._watch is not None:
            self._watch.close(self._socket)  # before the socket: see AuthWatch.close
            self._watch = None
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None
        return f" ({why})" if why else ""

    # -- the API ---------------------------------------------------------------------------

    def plan(self, state: State, agent_id: int, deadline_s: float | None = None) -> SearchResult:
        """Search one move for ``agent_id``. Raises `PlannerTimeout` when no complete result
        came in time and `PlannerError` for an error reply."""
        return self.plan_many([(state, agent_id)], deadline_s, window=1)[0]

    def plan_many(self, requests: Sequence[tuple[State, int]], deadline_s: float | None = None,
                  window: int = DEFAULT_WINDOW) -> list[SearchResult]:
        """`plan` for several ``(state, agent_id)`` requests (a demonstrator's games), with up
        to ``window`` of them in flight at once so that the service's planners work on them
        side by side. Results come in request order; each request gets the seed `plan`
        would have given it in that order, so the results do not depend on ``window`` or on
        which planner answered first. Each request has ``deadline_s`` from its sending; any
        error reply or missing reply raises as `plan` does (the others are dropped)."""
        deadline_s = self.timeout_s if deadline_s is None else float(deadline_s)
        if not deadline_s > 0:
            raise ValueError(f"deadline_s must be > 0, got {deadline_s!r}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        seeds = [int(self._rng.integers(0, 2**63)) for _ in requests]
        if self._socket is None:
            return [self._plan_local(state, agent_id, deadline_s, seed)
                    for (state, agent_id), seed in zip(requests, seeds)]
        # The service grants no request more than wire.MAX_DEADLINE_MS.
        deadline_s = min(deadline_s, wire.MAX_DEADLINE_MS / 1000.0)
        wait_s = min(self.timeout_s, deadline_s + _GRACE_S)
        results: list[SearchResult | None] = [None] * len(requests)
        pending: dict[int, tuple[int, float]] = {}  # request id -> (index, give-up time)
        sent = done = 0
        while done < len(requests):
            while sent < len(requests) and len(pending) < window:
                state, agent_id = requests[sent]
                request_id = next(self._ids)
                self._socket.send(wire.plan_request(request_id, state, agent_id,
                                                    deadline_s * 1000.0, self._settings_wire,
                                                    seeds[sent], as_json=self.as_json))
                pending[request_id] = (sent, time.monotonic() + wait_s)
                sent += 1
            reply = self._receive(min(end for _, end in pending.values()), wait_s)
            entry = pending.pop(reply.get("id"), None)
            if entry is None:
                # A late answer to an earlier request that timed out, or an error the
                # service could not tie to a request (it raises).
                if reply.get("id") is None:
                    self._raise_error(reply)
                continue
            self._raise_error(reply)
            results[entry[0]] = reply["result"]
            done += 1
        return results  # type: ignore[return-value]

    def stats(self) -> dict[str, Any]:
        """The service's counters, its planners' pids and those busy now
        (``{"counters": ..., "workers": [...], "busy": [...]}``)."""
        if self._socket is None:
            raise PlannerError(wire.BAD_REQUEST, "an in-process planner has no service stats")
        request_id = next(self._ids)
        reply = self._call(request_id, wire.stats_request(request_id), self.timeout_s)
        return {"counters": reply["counters"], "workers": reply.get("workers", []),
                "busy": reply.get("busy", [])}

    def close(self) -> None:
        self._disconnect()
        if self._context is not None:
            self._context.term()
            self._context = None

    def __enter__(self) -> PlannerClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals -------------------------------------------------------------------------

    def _plan_local(self, state: State, agent_id: int, deadline_s: float,
                    seed: int) -> SearchResult:
        result = search(state, agent_id, self.settings, seed, self.policy_fn,
                        stop_at=time.perf_counter() + deadline_s)
        if result.truncated:
            raise PlannerTimeout(f"deadline of {deadline_s:.3f} s passed after "
                                 f"{result.simulations} of {self.settings.rollouts} simulations")
        return result

    def _call(self, request_id: int, payload: bytes, wait_s: float) -> dict[str, Any]:
        self._socket.send(payload)  # copied: for a few hundred bytes cheaper than zero-copy
        end = time.monotonic() + wait_s
        while True:
            reply = self._receive(end, wait_s)
            if reply.get("id") != request_id and reply.get("id") is not None:
                continue  # a late answer to an earlier request that timed out
            self._raise_error(reply)
            return reply

    def _receive(self, end: float, wait_s: float) -> dict[str, Any]:
        """The next reply, decoded, or `PlannerTimeout` once ``end`` (monotonic) has passed.
        After a timeout the socket is replaced: a late reply would confuse no one (ids
        differ), but a fresh socket also drops a connection to a service that went away."""
        left = end - time.monotonic()
        if left <= 0 or not self._socket.poll(int(left * 1000) + 1, self._zmq.POLLIN):
            why = self._disconnect()
            self._connect()
            raise PlannerTimeout(f"no reply from {self.endpoint} within {wait_s:.3f} s"
                                 f"{why or ' (is the planner service running?)'}")
        return self._decode(self._socket.recv_multipart())

    @staticmethod
    def _decode(frames: list[bytes]) -> dict[str, Any]:
        try:
            return wire.decode_reply(frames[-1])
        except wire.WireError as e:
            raise PlannerError(wire.INTERNAL, f"malformed reply from the service: {e}") \
                from None

    @staticmethod
    def _raise_error(reply: dict[str, Any]) -> None:
        if reply["kind"] == wire.ERROR:
            if reply["code"] == wire.DEADLINE:
                raise PlannerTimeout(reply["reason"])
            raise PlannerError(reply["code"], reply["reason"])


__all__ = ["PlannerClient", "PlannerError", "PlannerTimeout"]
