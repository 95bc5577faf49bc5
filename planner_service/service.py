"""The planner service: a ZeroMQ ROUTER front and a pool of planner processes behind it.

::

    clients (DEALER) --> ROUTER front (bind)  [broker: envelope, queue, deadlines, supervise]
                              ROUTER back (ipc, private directory) <-- DEALER planner x N

The broker checks each request's envelope (`wire.decode_header`: version, kind, id,
deadline; a few microseconds) and answers ``stats`` itself; the planner that gets a ``plan``
validates the rest (`wire.decode_request`: settings and the whole state) and answers
``bad_request`` for what fails. So a request is decoded once, in the parallel planners, not
in the one broker loop that every request goes through; every refusal is still counted by
the broker, from the outcome byte the planner puts before its reply.

Credit-based flow control (the zguide's): the broker keeps up to ``prefetch`` requests
outstanding at each planner, so that the next one already waits in the planner's socket
when it finishes one (with ``prefetch=1`` a planner idles one broker round trip per move).
It gives a request to the planner with the fewest outstanding (least recently freed
first). It answers a ``deadline`` error for a request still queued, waiting at a planner or
being planned when its deadline passes, and drops the planner's late answer; a planner
also answers ``deadline`` itself for a request whose deadline passed before it started. It
polls the processes: a dead one is replaced, and every request it held is given to another
planner once (a second death answers ``planner_died``, so a request that kills planners
cannot kill the whole pool). A planner that dies young (before it said READY, or within
`_STABLE_S` of starting) is respawned after a delay that doubles with each such death, from
`_RESPAWN_BASE_S` up to `_RESPAWN_MAX_S` (a planner that cannot start, say for a broken
install, must not be restarted ten times a second); one that lived longer is replaced at
once. A planner still on a request ``cut_after_s`` past that request's deadline (hung, or
stopped) is killed and replaced: no request holds a planner much beyond its deadline, and
deadlines are at most `wire.MAX_DEADLINE_MS`.

Bounds on what clients can make the broker hold: each client (ROUTER identity) may have at
most ``max_in_flight`` requests queued or planned (beyond that it is answered ``busy``), every
frame is capped by ``zmq.MAXMSGSIZE`` (`wire.MAX_MESSAGE_BYTES`), and each client's receive
queue by a high-water mark. With ``keys`` the front is a CURVE server with the key folder's
allow-list (``transport.security``; refused handshakes are counted in the stats as
``auth_refused``); without keys a bind beyond loopback is refused unless ``insecure``.

Messages, broker to planner: one frame, ``ticket + deadline + request`` (ticket: 8-byte
int, deadline: a `time.monotonic` instant as an 8-byte double; one machine, one clock).
Planner to broker: ``READY`` once, then one frame ``ticket + outcome + reply``, ``outcome``
one byte, the index in `OUTCOMES` (``result`` or the error code of the reply). One frame,
not one per field: every frame and every ZeroMQ call costs the broker microseconds.

The broker forwards a reply untouched (the client validates it, `wire.decode_reply`) and
counts it by its outcome byte, and a planner takes what comes on its socket for a request
the broker has checked: both trust the other end. A planner's DEALER connects out, so only
the broker's backend can send to it; and the backend is a Unix socket in a directory only
this user can enter (mode 0700), so only this user's processes, which could kill or trace
the planners anyway, can connect to the broker's end. (ZeroMQ refuses a second peer with an
identity already connected.) Where ZeroMQ has no ``ipc`` transport the backend falls back
to 127.0.0.1 and an ephemeral port, which any local process can reach: the planners still
validate every request in full, and the clients every reply.
"""
from __future__ import annotations

import collections
import heapq
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zmq

from transport import bind_socket, check_endpoint

from . import wire
from .mcts import MCTSConfig, search

READY = b"READY"
OUTCOMES = ("result", wire.DEADLINE, wire.BAD_REQUEST, wire.INTERNAL)
"""What a planner's reply is, by the index the planner sends."""
_JOB_HEADER = struct.Struct("<Qd")  # ticket, deadline
_REPLY_HEADER = struct.Struct("<QB")  # ticket, outcome index
_OUTCOME_INDEX = {name: i for i, name in enumerate(OUTCOMES)}
# Plain ints: pyzmq's constants are enum members, whose arithmetic costs a Python call.
_EVENTS, _POLLIN, _SNDMORE = int(zmq.EVENTS), int(zmq.POLLIN), int(zmq.SNDMORE)
# How often the broker looks at its processes and how long a planner waits between checks
# that its parent still lives.
_SUPERVISE_S = 0.1
_PLANNER_POLL_MS = 500
# The broker's longest sleep: it wakes earlier for the next deadline or supervision.
_MAX_WAIT_S = 0.1
# Messages taken from one socket before the broker looks at the other one and the clock.
_BATCH = 256
# A planner stops this long before the deadline so that its answer can still travel back.
_MARGIN_S = 0.005
# At most this many retries of one request after planner deaths.
_MAX_RETRIES = 1
DEFAULT_PREFETCH = 2
# Respawn delays of a planner that dies young (see the module doc).
_STABLE_S = 5.0
_RESPAWN_BASE_S = 0.5
_RESPAWN_MAX_S = 30.0
DEFAULT_CUT_AFTER_S = 1.0
DEFAULT_MAX_IN_FLIGHT = 32
_FRONT_RCVHWM = 256

# The counter each outcome of a planner's reply adds to, by outcome index.
_OUTCOME_COUNTERS = tuple({"result": "served", wire.DEADLINE: "deadline_errors",
                           wire.BAD_REQUEST: "refused", wire.INTERNAL: "planner_errors"}[o]
                          for o in OUTCOMES)


# -- the planner process ---------------------------------------------------------------------


def planner_main(backend: str, identity: bytes, parent_pid: int,
                 defaults: dict[str, Any]) -> None:
    """Body of one planner process: connect, say READY, plan what comes in order, forever
    (it exits when its parent is gone)."""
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
            try:
                # With prefetch the next request is usually here already: no poll needed.
                frames = sock.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                sock.poll(_PLANNER_POLL_MS, zmq.POLLIN)
                continue
            if len(frames) != 1 or len(frames[0]) < _JOB_HEADER.size:
                continue  # only the broker talks to this socket; nothing to answer
            body = frames[0]
            ticket, deadline = _JOB_HEADER.unpack_from(body)
            outcome, reply = plan_reply(body[_JOB_HEADER.size:], deadline, base)
            sock.send(_REPLY_HEADER.pack(ticket, _OUTCOME_INDEX[outcome]) + reply)
    finally:
        sock.close(linger=0)
        context.term()


def plan_reply(payload: bytes, deadline: float, defaults: MCTSConfig) -> tuple[str, bytes]:
    """Validate and plan one request; returns ``(outcome, reply)``: the encoded reply (a
    result, or an error: ``bad_request``, ``deadline`` when the deadline passed before or
    during the search, ``internal``) and its outcome (one of `OUTCOMES`: ``"result"`` or
    the error code)."""
    try:
        request = wire.decode_request(payload, defaults)
    except wire.WireError as e:
        return _error(wire.peek_id(payload), wire.BAD_REQUEST, str(e))
    if isinstance(request, int):  # the broker answers stats itself; never sent here
        return _error(request, wire.BAD_REQUEST, "a planner answers plan requests only")
    left = deadline - time.monotonic() - _MARGIN_S
    if left <= 0:
        return _error(request.id, wire.DEADLINE, "the deadline passed before a planner started")
    try:
        result = search(request.state, request.agent_id, request.config, request.seed,
                        stop_at=time.perf_counter() + left)
    except Exception as e:  # a bug must become an error reply, not a dead pool
        return _error(request.id, wire.INTERNAL, f"{type(e).__name__}: {e}")
    if result.truncated:
        return _error(request.id, wire.DEADLINE,
                      f"deadline of {request.deadline_ms:.0f} ms passed after "
                      f"{result.simulations} of {request.config.rollouts} simulations")
    return "result", wire.result_reply(request.id, result)


def _error(request_id: int | None, code: str, reason: str) -> tuple[str, bytes]:
    return code, wire.error_reply(request_id, code, reason)


# -- the broker ------------------------------------------------------------------------------

# A job's life: queued at the broker -> sent to a planner -> done (answered, expired or
# failed). A retried job goes from sent back to queued.
_QUEUED, _SENT, _DONE = 0, 1, 2


@dataclass(eq=False)
class _Job:
    envelope: list[bytes]
    """The ROUTER frames before the payload (the client's identity, and the empty delimiter
    a REQ client adds): the reply goes back behind the same envelope."""
    request_id: int
    payload: bytes
    deadline: float
    retries: int = 0
    state: int = _QUEUED
    ticket: int = 0
    slot: int = -1
    """The planner slot it was sent to (while ``_SENT``)."""


@dataclass(eq=False)
class _Planner:
    slot: int
    generation: int
    process: Any
    ready: bool = False
    outstanding: dict[int, float] = field(default_factory=dict)
    """Tickets sent to it and not answered by it, in the order it plans them, with their
    deadlines. Expired ones stay until its late answer: they still hold its credit."""
    identity: bytes = b""
    started: float = 0.0
    failures: int = 0
    """Young deaths in a row of this slot's planners (sets the next respawn delay)."""
    dead: bool = False
    respawn_at: float = 0.0
    cut: bool = False
    """Killed by the broker for holding a request past its deadline (not a failure)."""
    ready_once: bool = False

    def __post_init__(self) -> None:
        self.identity = f"{self.slot}:{self.generation}".encode()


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
    respawns_delayed: int = 0
    planners_cut: int = 0
    busy: int = 0
    retried: int = 0
    late_replies: int = 0
    stats_requests: int = 0
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict[str, int]:
        d = {k: v for k, v in self.__dict__.items() if k != "extra"}
        d.update(self.extra)
        return d


class PlannerService:
    """A broker bound to ``bind`` with ``procs`` planner processes, each holding up to
    ``prefetch`` requests at a time; `serve` runs it until ``stop`` is set. ``defaults``
    fill the settings a request leaves out, but for the named variants
    (`wire.VARIANTS_OFF`), which each request turns on for itself: a service's defaults
    keep them off."""

    def __init__(self, bind: str, procs: int = 1, defaults: MCTSConfig = MCTSConfig(),
                 prefetch: int = DEFAULT_PREFETCH, keys: Any = None, insecure: bool = False,
                 max_in_flight: int = DEFAULT_MAX_IN_FLIGHT,
                 cut_after_s: float = DEFAULT_CUT_AFTER_S) -> None:
        from transport.security import check_bind

        if procs < 1:
            raise ValueError(f"procs must be >= 1, got {procs}")
        if prefetch < 1:
            raise ValueError(f"prefetch must be >= 1, got {prefetch}")
        if max_in_flight < 1:
            raise ValueError(f"max_in_flight must be >= 1, got {max_in_flight}")
        if not cut_after_s > 0:
            raise ValueError(f"cut_after_s must be > 0, got {cut_after_s}")
        on = [name for name, off in wire.VARIANTS_OFF.items() if getattr(defaults, name) != off]
        if on:
            raise ValueError(f"defaults: {', '.join(on)} are chosen by each request (a request "
                             f"leaves them out when off); a service's defaults keep them off")
        bind = check_endpoint(bind, bind=True, what="planner service endpoint")
        check_bind(bind, keys, insecure, "planner service")
        self.keys = keys
        self.max_in_flight = max_in_flight
        self.cut_after_s = cut_after_s
        self.auth: Any = None
        self._per_client: dict[bytes, int] = {}
        self.bind = bind
        self.procs = procs
        self.prefetch = prefetch
        self.defaults = defaults
        self.counters = Counters()
        self.endpoint: str | None = None
        self.bound = threading.Event()
        self.error: BaseException | None = None
        """Why `serve` ended early, when it ran in `start_thread`'s thread."""
        self._planners: list[_Planner] = []
        self._by_identity: dict[bytes, _Planner] = {}
        # _credit[k]: slots of ready planners with k requests outstanding (k < prefetch),
        # least recently freed first. A planner with all its credit used is in none.
        self._credit: list[collections.deque[int]] = [collections.deque()
                                                      for _ in range(prefetch)]
        # FIFO of jobs waiting for a planner; entries whose job expired meanwhile are
        # skipped when reached (``_queued`` counts the live ones).
        self._queue: collections.deque[_Job] = collections.deque()
        self._queued = 0
        self._in_flight: dict[int, _Job] = {}
        # Every job's (deadline, arrival, job) once: the broker's next deadline in O(1).
        # Answered jobs stay until they reach the top (counted in ``_stale``) or a rebuild.
        self._deadlines: list[tuple[float, int, _Job]] = []
        self._stale = 0
        self._arrivals = 0
        self._tickets = 0
        self._backend_endpoint = ""
        self._backend_dir: str | None = None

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
        front.setsockopt(zmq.MAXMSGSIZE, wire.MAX_MESSAGE_BYTES)
        front.setsockopt(zmq.RCVHWM, _FRONT_RCVHWM)
        try:
            if self.keys is not None:
                from transport.security import listen_securely

                self.auth = listen_securely(front, self.keys, "pi-a3c-planner")
            self.endpoint = bind_socket(front, self.bind, "the planner service endpoint")
            self._backend_endpoint = self._bind_backend(back)
            for slot in range(self.procs):
                self._add(self._spawn(slot, 0))
            self.bound.set()
            self._loop(front, back, stop)
        finally:
            self._stop_planners()
            front.close(linger=0)
            back.close(linger=0)
            context.term()
            if self._backend_dir is not None:
                shutil.rmtree(self._backend_dir, ignore_errors=True)
            self.bound.set()

    def _bind_backend(self, back) -> str:
        if zmq.has("ipc"):
            # mkdtemp makes the directory 0700: only this user can reach the socket in it.
            self._backend_dir = tempfile.mkdtemp(prefix="pi-a3c-planner-")
            back.bind(f"ipc://{os.path.join(self._backend_dir, 'backend')}")
        else:
            back.bind("tcp://127.0.0.1:*")
        return back.getsockopt_string(zmq.LAST_ENDPOINT)

    def start_thread(self, stop: threading.Event | None = None
                     ) -> tuple[threading.Thread, threading.Event]:
        """Run `serve` in a daemon thread; returns it and its stop event (``stop``, or a new
        one), once bound."""
        stop = stop if stop is not None else threading.Event()
        thread = threading.Thread(target=self._serve_in_thread, args=(stop,), daemon=True,
                                  name="planner-broker")
        thread.start()
        if not self.bound.wait(30.0):
            stop.set()
            raise RuntimeError(f"planner service did not bind {self.bind} within 30 s")
        if self.error is not None or self.endpoint is None:
            stop.set()
            thread.join(timeout=15.0)
            cause = self.error if self.error is not None else "it stopped before binding"
            raise RuntimeError(f"planner service did not start: {cause}")
        return thread, stop

    def _serve_in_thread(self, stop: threading.Event) -> None:
        # An exception must reach start_thread's caller (who says it in one line), not die
        # with the thread as an "Exception in thread" traceback on stderr.
        try:
            self.serve(stop)
        except Exception as exc:
            self.error = exc
            self.bound.set()

    def planner_pids(self) -> list[int]:
        return [p.process.pid for p in self._planners]

    def _spawn(self, slot: int, generation: int) -> _Planner:
        # A fresh interpreter per planner (not fork: the broker holds ZeroMQ sockets and
        # maybe threads; not multiprocessing's spawn: it re-imports the caller's __main__).
        planner = _Planner(slot, generation, None, started=time.monotonic())
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
        planner.process = subprocess.Popen(
            [sys.executable, "-m", "planner_service.service", self._backend_endpoint,
             planner.identity.decode(), str(os.getpid()), json.dumps(self.defaults.to_dict())],
            env=env, stdin=subprocess.DEVNULL)
        self.counters.planners_started += 1
        return planner

    def _add(self, planner: _Planner) -> None:
        if planner.slot < len(self._planners):
            self._planners[planner.slot] = planner
        else:
            self._planners.append(planner)
        self._by_identity[planner.identity] = planner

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
        now = time.monotonic()
        while not stop.is_set():
            # Sleep until a message, the next deadline or the next supervision, whichever
            # comes first (a fixed poll period would answer deadlines up to a period late).
            wake = next_check
            if self._deadlines and self._deadlines[0][0] < wake:
                wake = self._deadlines[0][0]
            wait = min(max(wake - now, 0.0), _MAX_WAIT_S)
            if poller.poll(int(wait * 1000.0 + 0.999)):
                # Planners first: their answers free credit for what the clients send.
                self._drain(back, self._on_planner, front)
                self._dispatch(back)
                self._drain(front, self._on_client, front)
            now = time.monotonic()
            if self._deadlines and self._deadlines[0][0] <= now:
                self._expire(now, front)
            if now >= next_check:
                self._supervise(front)
                next_check = now + _SUPERVISE_S
            self._dispatch(back)

    @staticmethod
    def _drain(sock, handler, front) -> None:
        """Handle what ``sock`` holds now, up to `_BATCH` messages, without a poll each
        (nor a `zmq.Again` at the end: raising one costs more than asking)."""
        for _ in range(_BATCH):
            if not sock.getsockopt(_EVENTS) & _POLLIN:
                return
            handler(sock.recv_multipart(), front)

    def _on_client(self, frames: list[bytes], front) -> None:
        self.counters.received += 1
        envelope, payload = frames[:-1], frames[-1]
        try:
            header = wire.decode_header(payload)
        except wire.WireError as e:
            self.counters.refused += 1
            front.send_multipart([*envelope, wire.error_reply(wire.peek_id(payload),
                                                              wire.BAD_REQUEST, str(e))])
            return
        if header.kind == wire.STATS:
            self.counters.stats_requests += 1
            front.send_multipart([*envelope, wire.stats_reply(
                header.id, {**self.counters.as_dict(), **self._gauges()}, self.planner_pids(),
                [p.process.pid for p in self._planners if p.outstanding])])
            return
        client = envelope[0]
        held = self._per_client.get(client, 0)
        if held >= self.max_in_flight:
            self.counters.busy += 1
            front.send_multipart([*envelope, wire.error_reply(
                header.id, wire.BUSY, f"{held} requests of this client are in flight already "
                                      f"(at most {self.max_in_flight})")])
            return
        self._per_client[client] = held + 1
        job = _Job(envelope, header.id, payload, time.monotonic() + header.deadline_ms / 1000.0)
        self._queue.append(job)
        self._queued += 1
        self._arrivals += 1
        heapq.heappush(self._deadlines, (job.deadline, self._arrivals, job))

    def _gauges(self) -> dict[str, int]:
        gauges = {"planners_ready": sum(p.ready for p in self._planners),
                  "queued": self._queued,
                  "in_flight": len(self._in_flight),
                  "outstanding": sum(len(p.outstanding) for p in self._planners),
                  "prefetch": self.prefetch, "clients": len(self._per_client)}
        if self.auth is not None:
            gauges.update(auth_accepted=self.auth.accepted, auth_refused=self.auth.refused)
        return gauges

    def _client_done(self, job: _Job) -> None:
        """One request of ``job``'s client fewer in flight."""
        client = job.envelope[0]
        held = self._per_client.get(client, 0) - 1
        if held > 0:
            self._per_client[client] = held
        else:
            self._per_client.pop(client, None)

    def _on_planner(self, frames: list[bytes], front) -> None:
        planner = self._by_identity.get(frames[0])
        if planner is None:
            return  # a replaced planner's last words
        if len(frames) == 2 and frames[1] == READY:
            if not planner.ready and not planner.ready_once:
                planner.ready = planner.ready_once = True
                self._credit[0].append(planner.slot)
            return
        if len(frames) != 2 or len(frames[1]) <= _REPLY_HEADER.size:
            return  # not what a planner sends; the request's deadline will answer it
        body = frames[1]
        ticket, outcome = _REPLY_HEADER.unpack_from(body)
        if ticket in planner.outstanding:
            self._release(planner, ticket)
        job = self._in_flight.pop(ticket, None)
        if job is None:
            self.counters.late_replies += 1
            return
        self._finish(job)
        if outcome >= len(_OUTCOME_COUNTERS):
            self._fail(front, job, wire.INTERNAL, f"planner sent an unknown outcome {outcome}")
            return
        counter = _OUTCOME_COUNTERS[outcome]
        setattr(self.counters, counter, getattr(self.counters, counter) + 1)
        _send(front, job.envelope, body[_REPLY_HEADER.size:])

    def _release(self, planner: _Planner, ticket: int) -> None:
        """``planner`` answered ``ticket``: one more credit (it moves one level down)."""
        held = len(planner.outstanding)
        del planner.outstanding[ticket]
        if not planner.ready:
            return
        if held < self.prefetch:
            self._credit[held].remove(planner.slot)
        self._credit[held - 1].append(planner.slot)

    def _finish(self, job: _Job) -> None:
        job.state = _DONE
        self._client_done(job)
        self._stale += 1  # its deadline entry is now dead weight
        if self._stale > 1024 and 2 * self._stale > len(self._deadlines):
            self._deadlines = [e for e in self._deadlines if e[2].state != _DONE]
            heapq.heapify(self._deadlines)
            self._stale = 0

    def _expire(self, now: float, front) -> None:
        """Answer ``deadline`` for what can no longer be served in time."""
        heap = self._deadlines
        while heap and heap[0][0] <= now:
            job = heapq.heappop(heap)[2]
            if job.state == _DONE:
                self._stale -= 1
                continue
            if job.state == _QUEUED:
                self._queued -= 1  # its queue entry is skipped when reached
                reason = "the deadline passed while the request waited for a planner"
            else:
                del self._in_flight[job.ticket]
                planner = self._planners[job.slot]
                if next(iter(planner.outstanding), None) == job.ticket:
                    reason = "the deadline passed while planning"
                else:
                    reason = ("the deadline passed while the request waited for a planner "
                              "(sent ahead to one still planning an earlier request)")
            job.state = _DONE
            self._client_done(job)
            self._fail(front, job, wire.DEADLINE, reason)

    def _fail(self, front, job: _Job, code: str, reason: str) -> None:
        if code == wire.DEADLINE:
            self.counters.deadline_errors += 1
        else:
            self.counters.planner_errors += 1
        front.send_multipart([*job.envelope, wire.error_reply(job.request_id, code, reason)])

    def _supervise(self, front) -> None:
        """Replace dead planners (young deaths after a growing delay); retry (once) every
        request they held; kill a planner still on a request well past its deadline."""
        now = time.monotonic()
        for planner in list(self._planners):
            if planner.dead:
                if now >= planner.respawn_at:
                    fresh = self._spawn(planner.slot, planner.generation + 1)
                    fresh.failures = planner.failures
                    self._add(fresh)
                continue
            if planner.process.poll() is None:
                head = next(iter(planner.outstanding.items()), None)
                if head is not None and now > head[1] + self.cut_after_s and not planner.cut:
                    # Its answer can no longer serve anyone, and it holds a planner slot.
                    planner.cut = True
                    self.counters.planners_cut += 1
                    planner.process.kill()
                continue
            self.counters.planner_deaths += 1
            del self._by_identity[planner.identity]
            if planner.ready:
                held = len(planner.outstanding)
                if held < self.prefetch:
                    self._credit[held].remove(planner.slot)
                planner.ready = False
            jobs = [self._in_flight.pop(t) for t in planner.outstanding if t in self._in_flight]
            # Back to the head of the queue, in the order the planner would have taken them.
            for job in reversed(jobs):
                if job.retries < _MAX_RETRIES:
                    job.retries += 1
                    job.state = _QUEUED
                    self.counters.retried += 1
                    self._queue.appendleft(job)
                    self._queued += 1
                else:
                    self._finish(job)
                    self._fail(front, job, wire.PLANNER_DIED,
                               "planner processes died planning this request")
            planner.outstanding.clear()
            young = not planner.cut and (not planner.ready_once
                                         or now - planner.started < _STABLE_S)
            failures = planner.failures + 1 if young else 0
            if failures == 0:
                self._add(self._spawn(planner.slot, planner.generation + 1))
                continue
            planner.dead, planner.failures = True, failures
            planner.respawn_at = now + min(_RESPAWN_MAX_S,
                                           _RESPAWN_BASE_S * 2.0 ** (failures - 1))
            self.counters.respawns_delayed += 1

    def _dispatch(self, back) -> None:
        """Send queued jobs to the planners with the most credit left."""
        while self._queued:
            level = next((k for k, slots in enumerate(self._credit) if slots), None)
            if level is None:
                return
            job = self._queue.popleft()
            while job.state != _QUEUED:  # expired while queued
                job = self._queue.popleft()
            self._queued -= 1
            slot = self._credit[level].popleft()
            if level + 1 < self.prefetch:
                self._credit[level + 1].append(slot)
            planner = self._planners[slot]
            self._tickets += 1
            ticket = self._tickets
            planner.outstanding[ticket] = job.deadline
            job.state, job.ticket, job.slot = _SENT, ticket, slot
            self._in_flight[ticket] = job
            back.send(planner.identity, _SNDMORE)
            back.send(_JOB_HEADER.pack(ticket, job.deadline) + job.payload)


def _send(sock, envelope: list[bytes], body: bytes) -> None:
    """``sock.send_multipart([*envelope, body])`` without its per-frame checks and enum
    arithmetic (a few microseconds a message in the broker's loop)."""
    for frame in envelope:
        sock.send(frame, _SNDMORE)
    sock.send(body)


def run_service(bind: str, procs: int, defaults: MCTSConfig, echo: Any = print,
                prefetch: int = DEFAULT_PREFETCH, keys: Any = None, insecure: bool = False,
                max_in_flight: int = DEFAULT_MAX_IN_FLIGHT) -> dict[str, int]:
    """Serve in the foreground until SIGINT or SIGTERM; returns the final counters. For the
    ``pi-a3c planner`` command."""
    import signal

    service = PlannerService(bind, procs, defaults, prefetch, keys=keys, insecure=insecure,
                             max_in_flight=max_in_flight)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        thread, _ = service.start_thread(stop)
        echo(f"planner service on {service.endpoint} with {procs} planner process(es), "
             f"prefetch {prefetch}, {'CURVE' if keys is not None else 'no keys'}, "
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
    if service.error is not None:
        raise RuntimeError(f"planner service failed: {service.error}")
    return counters


__all__ = ["DEFAULT_PREFETCH", "OUTCOMES", "Counters", "PlannerService", "plan_reply",
           "planner_main", "run_service"]

if __name__ == "__main__":
    # A planner process, started by `PlannerService._spawn`: backend, identity, parent pid,
    # default settings as JSON.
    _backend, _identity, _parent, _defaults = sys.argv[1:5]
    try:
        planner_main(_backend, _identity.encode(), int(_parent), json.loads(_defaults))
    except KeyboardInterrupt:
        pass
