"""Hostile input, bounded in count and time: thousands of malformed messages to the parameter
server, its stats socket and the planner service, over real sockets on 127.0.0.1, while two
honest workers keep training. Every message is refused with a counted reason, the honest
workers' pushes are all applied, the weights stay finite, the stats keep answering and
nothing crashes. The counts are printed (``pytest -s``) for docs/reliability.md.

Seeded: a failure replays exactly with the same ``FUZZ_SEED``.
"""
from __future__ import annotations

import os
import threading
import time
from collections import Counter

import msgpack
import numpy as np
import zmq

import env
from parameter_server import protocol as P
from parameter_server.client import ServerClient, StatsClient
from planner_service import wire
from planner_service.client import PlannerClient
from tests.test_planner_pool import ready, shut, start
from tests.test_server import WIN, make_grads, make_weights, running

SEED = int(os.environ.get("FUZZ_SEED", "20261215"))
SERVER_MESSAGES = 3000
STATS_MESSAGES = 400
PLANNER_MESSAGES = 800
TIME_BOUND_S = 120.0  # the whole fuzzing, on a busy 2-core machine; ~15 s on a quiet one


def _header(raw: bytes) -> dict:
    return msgpack.unpackb(raw)


def _frames_of(frames: list) -> list[bytes]:
    return [f.tobytes() if isinstance(f, np.ndarray) else bytes(f) for f in frames]


class ServerFuzz:
    """Malformed requests for a server with ``spec`` tensors, by category (each refused)."""

    def __init__(self, rng: np.random.Generator, spec: dict, epoch: int) -> None:
        self.rng = rng
        self.spec = spec
        self.epoch = epoch

    def grads(self, fill: float | None = None) -> dict:
        out = {k: self.rng.standard_normal(s).astype(np.float32) for k, s in self.spec.items()}
        if fill is not None:
            name = list(out)[self.rng.integers(len(out))]
            flat = out[name].reshape(-1)
            flat[self.rng.integers(flat.size)] = fill
        return out

    def push(self, **header_changes) -> list[bytes]:
        frames = _frames_of(P.encode_push(1, "a3c", "fuzz", 0, self.grads(), epoch=self.epoch))
        if header_changes:
            h = _header(frames[1])
            h.update(header_changes)
            frames[1] = msgpack.packb(h)
        return frames

    def random_bytes(self):
        return [self.rng.bytes(int(self.rng.integers(0, 64))) for _ in
                range(int(self.rng.integers(1, 5)))]

    def wrong_frame_count(self):
        frames = self.push()
        choice = self.rng.integers(3)
        if choice == 0:
            return frames[:2]  # a push without its buffer
        if choice == 1:
            return frames + [frames[2]]  # two buffers
        return _frames_of(P.encode_heartbeat(1, "a3c", "fuzz")) + [b"\0" * 8]

    def truncated(self):
        frames = self.push()
        frames[2] = frames[2][:int(self.rng.integers(0, len(frames[2])))]
        return frames

    def oversized(self):
        frames = self.push()
        frames[2] = frames[2] + self.rng.bytes(int(self.rng.integers(1, 4096)))
        return frames

    def wrong_shape(self):
        h = _header(self.push()[1])
        entry = h["tensors"][int(self.rng.integers(len(h["tensors"])))]
        entry[2] = [int(d) + 1 for d in entry[2]] or [2]
        return [P.PUSH, msgpack.packb(h), self.push()[2]]

    def wrong_dtype(self):
        h = _header(self.push()[1])
        h["tensors"][0][1] = str(self.rng.choice(["float64", "int32", "float16", "<f4", ""]))
        return [P.PUSH, msgpack.packb(h), self.push()[2]]

    def non_finite(self):
        g = self.grads(fill=float(self.rng.choice([np.nan, np.inf, -np.inf])))
        return _frames_of(P.encode_push(1, "a3c", "fuzz", 0, g, epoch=self.epoch))

    def huge_gradient(self):
        # Finite (the one-sum check lets them through) but far past the server's norm cap.
        g = self.grads(fill=float(self.rng.choice([1e30, -1e20, 3e38])))
        return _frames_of(P.encode_push(1, "a3c", "fuzz", 0, g, epoch=self.epoch))

    def huge_report(self):
        ep = dict(WIN)
        key = str(self.rng.choice(["reward", "length", "frames"]))
        ep[key] = 1e300 if key == "reward" else 10**15
        h = _header(_frames_of(P.encode_report(1, "a3c", "fuzz", [WIN]))[1])
        h["episodes"] = [ep]
        return [P.REPORT, msgpack.packb(h)]

    def bad_report(self):
        ep = dict(WIN)
        key = str(self.rng.choice(["reward", "length", "frames", "result", "suicide"]))
        ep[key] = {"reward": float("nan"), "length": -5, "frames": "many", "result": "draw",
                   "suicide": 3}[key]
        h = _header(_frames_of(P.encode_report(1, "a3c", "fuzz", [WIN]))[1])
        h["episodes"] = [ep]
        return [P.REPORT, msgpack.packb(h)]

    def unknown_kind(self):
        kind = bytes([int(self.rng.choice([0x00, 0x0c, 0x7f, 0xff]))])
        if self.rng.random() < 0.5:
            kind = self.rng.choice([P.WELCOME, P.PUSH_REPLY, P.ACK, P.STATS_REPLY])
        return [kind, self.push()[1]]

    def unknown_role(self):
        return self.push(role=str(self.rng.choice(["admin", "A3C", "", "x" * 65, "evil"])))

    def future_version(self):
        return self.push(base_version=int(self.rng.integers(10**6, 10**9)))

    def negative_version(self):
        return self.push(base_version=-int(self.rng.integers(10**6, 10**9)))

    def wrong_epoch(self):
        return self.push(epoch=int(self.rng.choice([0, self.epoch + 1, P.MAX_EPOCH,
                                                    P.MAX_EPOCH + 1, -1])))

    def huge_declared(self):
        h = _header(self.push()[1])
        h["tensors"] = [["x", "float32", [1 << 20, 1 << 20]]] if self.rng.random() < 0.5 else \
            [[f"t{i}", "float32", [1]] for i in range(P.MAX_TENSORS + 1)]
        return [P.PUSH, msgpack.packb(h), b"\0" * 64]

    def bad_header(self):
        choice = self.rng.integers(4)
        if choice == 0:
            return [P.PUSH, b"\xc1\xc1", b""]
        if choice == 1:
            return [P.HELLO, msgpack.packb([1, 2, 3])]
        if choice == 2:
            return [P.PULL, msgpack.packb({"v": P.PROTOCOL_VERSION, "seq": "one"})]
        return [P.HELLO, msgpack.packb({"v": 2, "seq": 1, "role": "a3c", "wid": "old"})]

    CATEGORIES = ("random_bytes", "wrong_frame_count", "truncated", "oversized", "wrong_shape",
                  "wrong_dtype", "non_finite", "huge_gradient", "bad_report", "huge_report", "unknown_kind", "unknown_role",
                  "future_version", "negative_version", "wrong_epoch", "huge_declared",
                  "bad_header")


def _honest(endpoint: str, role: str, stop: threading.Event, out: dict) -> None:
    """A worker that pushes and pulls until stopped; records what the server did with it."""
    accepted = refused = 0
    try:
        with ServerClient(endpoint, role, f"honest-{role}", timeout_s=20) as c:
            version = c.register().version
            i = 0
            while not stop.is_set():
                r = c.push(version, make_grads(i), frames=10, episodes=[WIN],
                           want_weights=False)
                accepted += r.accepted
                refused += not r.accepted
                fresh = c.pull(version)
                version = fresh.version if fresh is not None else version
                i += 1
    except Exception as exc:  # reported by the test, not swallowed
        out["error"] = repr(exc)
    out.update(accepted=accepted, refused=refused)


def test_fuzz_server_stats_and_planner():
    rng = np.random.default_rng(SEED)
    started = time.monotonic()
    with running(max_staleness=10**5) as server:
        spec = dict(server.layout)
        fuzz = ServerFuzz(rng, spec, server.epoch)
        stop = threading.Event()
        honest = {role: {} for role in ("a3c", "demonstrator")}
        threads = [threading.Thread(target=_honest, args=(server.endpoint, role, stop, out))
                   for role, out in honest.items()]
        for t in threads:
            t.start()
        ctx = zmq.Context.instance()
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(server.endpoint)
        sent = Counter()
        answered = 0
        try:
            for n in range(SERVER_MESSAGES):
                assert time.monotonic() - started < TIME_BOUND_S, f"fuzzing too slow at {n}"
                category = fuzz.CATEGORIES[n % len(fuzz.CATEGORIES)]
                frames = getattr(fuzz, category)()
                sent[category] += 1
                sock.send_multipart(frames)
                if len(frames) >= 2:  # anything the server can parse a kind from is answered
                    assert sock.poll(10_000), f"no answer to {category}"
                    reply = sock.recv_multipart()
                    decoded = P.decode_reply(reply)
                    assert isinstance(decoded, (P.ErrorReply, P.PushReply)), (category, decoded)
                    assert not getattr(decoded, "accepted", False), category
                    answered += 1
            # Frames over MAXMSGSIZE: ZeroMQ drops the connection before allocating them.
            cap = server._router.getsockopt(zmq.MAXMSGSIZE)
            for _ in range(3):
                big = ctx.socket(zmq.DEALER)
                big.setsockopt(zmq.LINGER, 0)
                big.connect(server.endpoint)
                big.send_multipart([P.PUSH, fuzz.push()[1], b"\0" * (cap + 1)])
                assert not big.poll(300)
                big.close(linger=0)
            # The stats socket: junk of every shape, from REQ and from raw DEALER sockets.
            stats_req = ctx.socket(zmq.DEALER)
            stats_req.setsockopt(zmq.LINGER, 0)
            stats_req.connect(server.stats_endpoint)
            stats_answered = 0
            for n in range(STATS_MESSAGES):
                choice = n % 4
                if choice == 0:  # REQ-shaped (empty delimiter) junk: answered with an error
                    stats_req.send_multipart([b"", *fuzz.random_bytes()])
                elif choice == 1:
                    stats_req.send_multipart([b"", *fuzz.push()])
                elif choice == 2:
                    stats_req.send_multipart([b"", P.STATS_REQUEST, b"\xc1"])
                else:  # no delimiter (no empty frame): nothing to answer behind, counted
                    stats_req.send_multipart([b"x" + f for f in fuzz.random_bytes()])
                    continue
                assert stats_req.poll(10_000), "stats socket stopped answering"
                frames = stats_req.recv_multipart()
                assert "error" in P.decode_stats_reply(frames[1:])
                stats_answered += 1
            stats_req.close(linger=0)
        finally:
            sock.close(linger=0)
            stop.set()
            for t in threads:
                t.join(timeout=30)
        with StatsClient(server.stats_endpoint, timeout_s=10) as st:
            snap = st.snapshot()
        weights_finite = bool(np.isfinite(server._flat).all())
    server_s = time.monotonic() - started

    # Every fuzz message refused and counted; every honest push applied.
    refused = snap["refused"]
    stats_refused = refused.pop("malformed-stats", 0)
    honest_pushes = sum(o["accepted"] for o in honest.values())
    assert all("error" not in o for o in honest.values()), honest
    assert all(o["accepted"] > 0 and o["refused"] == 0 for o in honest.values()), honest
    assert sum(refused.values()) == SERVER_MESSAGES, (refused, sent)
    assert stats_refused == STATS_MESSAGES
    assert snap["updates"] == honest_pushes == snap["version"]
    assert weights_finite
    assert set(snap["workers"]) <= {"honest-a3c", "honest-demonstrator", "fuzz"}
    assert set(snap["roles"]) <= {"a3c", "demonstrator"}

    # The planner service: junk of every shape, each answered as a bad request.
    planner_counts, planner_s = _fuzz_planner(rng)
    print(f"\nFIGURE fuzz (seed {SEED}): server {SERVER_MESSAGES} messages "
          f"({answered} answered, {SERVER_MESSAGES - answered} without a readable kind), "
          f"refused by reason {dict(sorted(refused.items()))}; 3 frames over MAXMSGSIZE "
          f"dropped by ZeroMQ; stats socket {STATS_MESSAGES} refused ({stats_answered} "
          f"answered); honest pushes all applied: {honest_pushes} "
          f"({ {r: o['accepted'] for r, o in honest.items()} }); weights finite; "
          f"{server_s:.1f} s. Planner: {PLANNER_MESSAGES} messages, counters "
          f"{planner_counts}; {planner_s:.1f} s")


def _fuzz_planner(rng: np.random.Generator) -> tuple[dict, float]:
    t0 = time.monotonic()
    svc, thread, stop = start(max_in_flight=4)
    try:
        ready(svc)
        state = env.new_game("mini", seed=7)
        good = wire.plan_request(1, state, 0, 5000.0, {"rollouts": 5}, 1)
        msg = msgpack.unpackb(good)
        variants = [
            lambda: rng.bytes(int(rng.integers(0, 200))),
            lambda: good[:int(rng.integers(1, len(good)))],  # truncated
            lambda: msgpack.packb({**msg, "v": int(rng.integers(2, 99))}),
            lambda: msgpack.packb({**msg, "kind": str(rng.choice(["dance", "PLAN", ""]))}),
            lambda: msgpack.packb({**msg, "id": [-1, 1.5, "7", None][int(rng.integers(4))]}),
            lambda: msgpack.packb({**msg, "deadline_ms": float(rng.choice(
                [0.0, -1.0, np.nan, np.inf, 1e9]))}),
            lambda: msgpack.packb({**msg, "agent_id": int(rng.integers(4, 1000))}),
            lambda: msgpack.packb({**msg, "settings": {"rollouts": int(rng.integers(10**6,
                                                                                    10**9))}}),
            lambda: msgpack.packb({**msg, "settings": {"depth": -3, "c": "x"}}),
            lambda: msgpack.packb({**msg, "state": rng.bytes(int(rng.integers(0, 300)))}),
            lambda: msgpack.packb({**msg, "state": msgpack.packb(["mini", 10**12, -1, b"",
                                                                  [], [], [], []])}),
            lambda: msgpack.packb([msg]),
        ]
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(svc.endpoint)
        try:
            for n in range(PLANNER_MESSAGES):
                assert time.monotonic() - t0 < TIME_BOUND_S
                sock.send(variants[n % len(variants)]())
                assert sock.poll(10_000), "the planner service stopped answering"
                reply = wire.decode_reply(sock.recv())
                assert reply["kind"] == "error" and reply["code"] == wire.BAD_REQUEST, reply
            sock.send(good)  # and it still plans
            assert sock.poll(30_000)
            assert wire.decode_reply(sock.recv())["kind"] == "result"
        finally:
            sock.close(linger=0)
        with PlannerClient(svc.endpoint, timeout_s=10.0) as c:
            counters = c.stats()["counters"]
        assert counters["refused"] == PLANNER_MESSAGES and counters["served"] == 1
        assert counters["planner_deaths"] == 0 and counters["planner_errors"] == 0
        keep = ("received", "refused", "served", "planner_deaths", "planner_errors")
        return {k: counters[k] for k in keep}, time.monotonic() - t0
    finally:
        shut(thread, stop)
