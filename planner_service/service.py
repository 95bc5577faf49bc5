"""The planner service: a ZeroMQ ROUTER front and a pool of planner processes behind it.

::

    clients (DEALER) --> ROUTER front (bind)  [broker: validate, queue, deadlines, supervise]
                              ROUTER back (127.0.0.1, ephemeral) <-- DEALER planner x N

The broker validates every request itself (so refusals are counted in one place), queues
good ones, and hands each to an idle planner process (least recently freed first). It
answers a ``deadline`` error for a request still queued, or still being planned, when its
deadline passes, and drops the planner's late answer. It polls the processes: a dead one is
replaced, and a request it was planning is given to another planner once (a second death
answers ``planner_died``, so a request that kills planners cannot kill the whole pool).

Frames, broker to planner: ``[ticket, deadline, request]`` (ticket: 8-byte int, deadline: a
`time.monotonic` instant as an 8-byte double; one machine, one clock). Planner to broker:
``[b"READY"]`` once, then ``[ticket, reply]``.
"""
from __future__ import annotations

import collections
import json
import os
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zmq

from . import wire
from .mcts import MCTSConfig, search

READY = b"READY"
_TICKET = struct.Struct("<Q")
_DEADLINE = struct.Struct("<d")
# How often the broker looks at its processes and how long a planner waits between checks
# that its parent still lives.
_SUPERVISE_S = 0.1
_PLANNER_POLL_MS = 500
# A planner stops this long before the deadline so that its answer can still travel back.
_MARGIN_S = 0.005
# At most this many retries of one request after planner deaths.
_MAX_RETRIES = 1


# -- the planner process ---------------------------------------------------------------------


def planner_main(backend: str, identity: bytes, parent_pid: int,
                 defaults: dict[str, Any]) -> None:
    """Body of one planner process: connect, say READY, plan what comes, forever (it exits
    when its parent is gone)."""
    base = MCTSConfig(**defaults)
    if base.compiled:
        # Load the compiled search before saying READY, so that no request pays for it
        # (a fraction of a second from numba's cache; several seconds on a first run).
        from .jit_search import warm_up

        warm_up()
    context = zmq.Context()
    sock = context.socket(zmq.DEALER)
    sock.setsockopt(zmq.IDENTITY, identity)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(backend)
    sock.send(READY)
    try:
        while os.getppid() == parent_pid:
            if not sock.poll(_PLANNER_POLL_MS, zmq.POLLIN):
                continue
            frames = sock.recv_multipart()
            if len(frames) != 3:
                continue  # only the broker talks to this socket; nothing to answer
            ticket, deadline_frame, payload = frames
            deadline = _DEADLINE.unpack(deadline_frame)[0]
            sock.send_multipart([ticket, plan_reply(payload, deadline, base)])
    finally:
        sock.close(linger=0)
        context.term()


def plan_reply(payload: bytes, deadline: float, defaults: MCTSConfig) -> bytes:
    """Plan one request (already validated by the broker, decoded again here) and encode
    the reply: a result, or a ``deadline`` error when the search could not finish in time."""
    try:
        request = wire.decode_request(payload, defaults)
    except wire.WireError as e:
        return wire.error_reply(wire.peek_id(payload), wire.BAD_REQUEST, str(e))
    left = deadline - time.monotonic() - _MARGIN_S
    if left <= 0:
        return wire.error_reply(request.id, wire.DEADLINE,
                                "the deadline passed before a planner started")
    try:
        result = search(request.state, request.agent_id, request.config, request.seed,
                        stop_at=time.perf_counter() + left)
    except Exception as e:  # a bug must become an error reply, not a dead pool
        return wire.error_reply(request.id, wire.INTERNAL, f"{type(e).__name__}: {e}")
    if result.truncated:
        return wire.error_reply(
            request.id, wire.DEADLINE,
            f"deadline of {request.deadline_ms:.0f} ms passed after {result.simulations} of "
            f"{request.config.rollouts} simulations")
    return wire.result_reply(request.id, result)


# -- the broker ------------------------------------------------------------------------------


@dataclass
class _Job:
    envelope: list[bytes]
    """The ROUTER frames before the payload (the client's identity, and the empty delimiter
    a REQ client adds): the reply goes back behind the same envelope."""
    request_id: int
    payload: bytes
    deadline: float
    retries: int = 0


@dataclass
class _Planner:
    slot: int
    generation: int
    process: Any
    ready: bool = False
    ticket: int | None = None

    @property
    def identity(self) -> bytes:
        return f"{self.slot}:{self.generation}".encode()


@dataclass
class Counters:
    """What the service did since it started (sent in ``stats`` replies)."""

    received: int = 0
    served: int = 0
    refused: int = 0
    deadline_errors: int = 0
    planner_errors: int = 0
    planner_deaths: int = 0
    planners_started: int = 0
    retried: int = 0
    late_replies: int = 0
    stats_requests: int = 0
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict[str, int]:
        d = {k: v for k, v in self.__dict__.items() if k != "extra"}
        d.update(self.extra)
        return d


class PlannerService:
    """A broker bound to ``bind`` with ``procs`` planner processes; `serve` runs it until
    ``stop`` is set. ``defaults`` fill the settings a request leaves out."""

    def __init__(self, bind: str, procs: int = 1, defaults: MCTSConfig = MCTSConfig()) -> None:
        if procs < 1:
            raise ValueError(f"procs must be >= 1, got {procs}")
        self.bind = bind
        self.procs = procs
        self.defaults = defaults
        self.counters = Counters()
        self.endpoint: str | None = None
        self.bound = threading.Event()
        self._planners: list[_Planner] = []
        self._idle: collections.deque[int] = collections.deque()
        self._queue: collections.deque[_Job] = collections.deque()
        self._in_flight: dict[int, _Job] = {}
        self._tickets = 0
        self._backend_endpoint = ""

    # -- lifecycle -----------------------------------------------------------------------

    def serve(self, stop: threading.Event | None = None) -> None:
        """Bind, start the planners and broker requests until ``stop`` is set."""
        stop = stop or threading.Event()
        context = zmq.Context()
        front = context.socket(zmq.ROUTER)
        back = context.socket(zmq.ROUTER)
        for sock in (front, back):
            sock.setsockopt(zmq.LINGER, 0)
        # Drop replies to clients that went away instead of raising.
        front.setsockopt(zmq.ROUTER_MANDATORY, 0)
        try:
            front.bind(self.bind)
            self.endpoint = front.getsockopt_string(zmq.LAST_ENDPOINT)
            back.bind("tcp://127.0.0.1:*")
            self._backend_endpoint = back.getsockopt_string(zmq.LAST_ENDPOINT)
            for slot in range(self.procs):
                self._planners.append(self._spawn(slot, 0))
            self.bound.set()
            self._loop(front, back, stop)
        finally:
            self._stop_planners()
            front.close(linger=0)
            back.close(linger=0)
            context.term()
            self.bound.set()

    def start_thread(self, stop: threading.Event | None = None
                     ) -> tuple[threading.Thread, threading.Event]:
        """Run `serve` in a daemon thread; returns it and its stop event (``stop``, or a new
        one), once bound."""
        stop = stop if stop is not None else threading.Event()
        thread = threading.Thread(target=self.serve, args=(stop,), daemon=True,
                                  name="planner-broker")
        thread.start()
        if not self.bound.wait(30.0) or self.endpoint is None:
            stop.set()
            raise RuntimeError(f"planner service did not bind {self.bind} within 30 s")
        return thread, stop

    def planner_pids(self) -> list[int]:
        return [p.process.pid for p in self._planners]

    def _spawn(self, slot: int, generation: int) -> _Planner:
        # A fresh interpreter per planner (not fork: the broker holds ZeroMQ sockets and
        # maybe threads; not multiprocessing's spawn: it re-imports the caller's __main__).
        planner = _Planner(slot, generation, None)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
        planner.process = subprocess.Popen(
            [sys.executable, "-m", "planner_service.service", self._backend_endpoint,
             planner.identity.decode(), str(os.getpid()), json.dumps(self.defaults.to_dict())],
            env=env, stdin=subprocess.DEVNULL)
        self.counters.planners_started += 1
        return planner

    def _stop_planners(self) -> None:
        for p in self._planners:
            if p.process.poll() is None:
                p.process.terminate()
        for p in self._planners:
            try:
                p.process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                p.process.kill()
                p.process.wait(timeout=5.0)

    # -- the loop: one handler per event kind ----------------------------------------------

    def _loop(self, front, back, stop: threading.Event) -> None:
        poller = zmq.Poller()
        poller.register(front, zmq.POLLIN)
        poller.register(back, zmq.POLLIN)
        next_check = 0.0
        while not stop.is_set():
            events = dict(poller.poll(20))
            if back in events:
                while back.poll(0, zmq.POLLIN):
                    self._on_planner(back.recv_multipart(), front)
            if front in events:
                while front.poll(0, zmq.POLLIN):
                    self._on_client(front.recv_multipart(), front)
            now = time.monotonic()
            self._expire(now, front)
            if now >= next_check:
                self._supervise(front)
                next_check = now + _SUPERVISE_S
            self._dispatch(back, front)

    def _on_client(self, frames: list[bytes], front) -> None:
        self.counters.received += 1
        envelope, payload = frames[:-1], frames[-1]
        try:
            request = wire.decode_request(payload, self.defaults)
        except wire.WireError as e:
            self.counters.refused += 1
            front.send_multipart([*envelope, wire.error_reply(wire.peek_id(payload),
                                                              wire.BAD_REQUEST, str(e))])
            return
        if isinstance(request, int):
            self.counters.stats_requests += 1
            gauges = {"planners_ready": sum(p.ready for p in self._planners),
                      "queued": len(self._queue), "in_flight": len(self._in_flight)}
            busy = [p.process.pid for p in self._planners if p.ticket is not None]
            front.send_multipart([*envelope, wire.stats_reply(
                request, {**self.counters.as_dict(), **gauges}, self.planner_pids(), busy)])
            return
        deadline = time.monotonic() + request.deadline_ms / 1000.0
        self._queue.append(_Job(envelope, request.id, payload, deadline))

    def _on_planner(self, frames: list[bytes], front) -> None:
        identity = frames[0]
        planner = next((p for p in self._planners if p.identity == identity), None)
        if planner is None:
            return  # a replaced planner's last words
        if len(frames) == 2 and frames[1] == READY:
            planner.ready = True
            self._idle.append(planner.slot)
            return
        if len(frames) != 3:
            return
        ticket = _TICKET.unpack(frames[1])[0]
        if planner.ticket == ticket:
            planner.ticket = None
            self._idle.append(planner.slot)
        job = self._in_flight.pop(ticket, None)
        if job is None:
            self.counters.late_replies += 1
            return
        reply = frames[2]
        try:
            kind = wire.decode_reply(reply)
        except wire.WireError as e:
            self._fail(front, job, wire.INTERNAL, f"planner sent a malformed reply: {e}")
            return
        if kind["kind"] == wire.RESULT:
            self.counters.served += 1
        elif kind.get("code") == wire.DEADLINE:
            self.counters.deadline_errors += 1
        else:
            self.counters.planner_errors += 1
        front.send_multipart([*job.envelope, reply])

    def _expire(self, now: float, front) -> None:
        """Answer ``deadline`` for what can no longer be served in time."""
        if self._queue and any(job.deadline <= now for job in self._queue):
            keep = collections.deque()
            for job in self._queue:
                if job.deadline <= now:
                    self._fail(front, job, wire.DEADLINE,
                               "the deadline passed while the request waited for a planner")
                else:
                    keep.append(job)
            self._queue = keep
        for ticket in [t for t, job in self._in_flight.items() if job.deadline <= now]:
            job = self._in_flight.pop(ticket)
            self._fail(front, job, wire.DEADLINE, "the deadline passed while planning")

    def _fail(self, front, job: _Job, code: str, reason: str) -> None:
        if code == wire.DEADLINE:
            self.counters.deadline_errors += 1
        else:
            self.counters.planner_errors += 1
        front.send_multipart([*job.envelope, wire.error_reply(job.request_id, code, reason)])

    def _supervise(self, front) -> None:
        """Replace dead planners; retry (once) what they were planning."""
        for i, planner in enumerate(self._planners):
            if planner.process.poll() is None:
                continue
            self.counters.planner_deaths += 1
            if planner.slot in self._idle:
                self._idle.remove(planner.slot)
            if planner.ticket is not None:
                job = self._in_flight.pop(planner.ticket, None)
                if job is not None:
                    if job.retries < _MAX_RETRIES:
                        job.retries += 1
                        self.counters.retried += 1
                        self._queue.appendleft(job)
                    else:
                        self._fail(front, job, wire.PLANNER_DIED,
                                   "planner processes died planning this request")
            self._planners[i] = self._spawn(planner.slot, planner.generation + 1)

    def _dispatch(self, back, front) -> None:
        while self._queue and self._idle:
            job = self._queue.popleft()
            planner = self._planners[self._idle.popleft()]
            self._tickets += 1
            ticket = self._tickets
            planner.ticket = ticket
            self._in_flight[ticket] = job
            back.send_multipart([planner.identity, _TICKET.pack(ticket),
                                 _DEADLINE.pack(job.deadline), job.payload])


def run_service(bind: str, procs: int, defaults: MCTSConfig,
                echo: Any = print) -> dict[str, int]:
    """Serve in the foreground until SIGINT or SIGTERM; returns the final counters. For the
    ``pi-a3c planner`` command."""
    import signal

    service = PlannerService(bind, procs, defaults)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        thread, _ = service.start_thread(stop)
        echo(f"planner service on {service.endpoint} with {procs} planner process(es), "
             f"defaults {defaults}")
        while thread.is_alive() and not stop.wait(0.5):
            pass
        stop.set()
        thread.join(timeout=15.0)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    counters = service.counters.as_dict()
    echo(f"stopped; counters {counters}")
    return counters


__all__ = ["Counters", "PlannerService", "plan_reply", "planner_main", "run_service"]

if __name__ == "__main__":
    # A planner process, started by `PlannerService._spawn`: backend, identity, parent pid,
    # default settings as JSON.
    _backend, _identity, _parent, _defaults = sys.argv[1:5]
    try:
        planner_main(_backend, _identity.encode(), int(_parent), json.loads(_defaults))
    except KeyboardInterrupt:
        pass
