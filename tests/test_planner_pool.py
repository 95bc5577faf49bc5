"""The planner pool's bounds and its supervision, with real planner processes on 127.0.0.1:
CURVE and the allow-list on the front, a per-client in-flight limit, the longest deadline, the
respawn backoff of planners that die young, and a planner held past a deadline (here: stopped
with SIGSTOP) that is cut and replaced."""
from __future__ import annotations

import os
import pickle
import signal
import time

import msgpack
import pytest
import zmq

import env
from transport import security as S
from planner_service import service as service_module
from planner_service import wire
from planner_service.client import PlannerClient, PlannerTimeout
from planner_service.mcts import MCTSConfig
from planner_service.service import PlannerService
from tests.test_planner_service import wait_for


def start(**kwargs):
    svc = PlannerService("tcp://127.0.0.1:*", defaults=MCTSConfig(rollouts=30), **kwargs)
    thread, stop = svc.start_thread()
    return svc, thread, stop


def shut(thread, stop):
    stop.set()
    thread.join(timeout=15.0)
    assert not thread.is_alive()


def ready(svc, n: int = 1, keys=None) -> None:
    with PlannerClient(svc.endpoint, timeout_s=5.0, keys=keys) as c:
        wait_for(lambda: c.stats()["counters"]["planners_ready"] == n, 60.0, "planners")


def dealer(endpoint: str, keys=None) -> zmq.Socket:
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    S.secure_client_socket(sock, keys)
    sock.connect(endpoint)
    return sock


def test_a_curve_planner_service_serves_allowed_keys_and_counts_refused_ones(tmp_path):
    S.generate_keys(tmp_path / "k", ("demo",))
    S.generate_keys(tmp_path / "other", ("stranger",))
    server_keys = S.load_server_keys(tmp_path / "k")
    demo = S.load_client_keys(tmp_path / "k", "demo")
    own = S.load_client_keys(tmp_path / "other", "stranger")
    stranger = S.ClientKeys(demo.server_public, own.public, own.secret, "stranger", own.directory)
    svc, thread, stop = start(keys=server_keys)
    try:
        ready(svc, keys=demo)
        state = env.new_game("mini", seed=1)
        with PlannerClient(svc.endpoint, timeout_s=10.0, keys=demo,
                           settings=MCTSConfig(rollouts=10, depth=4, seed=1)) as c:
            assert 0 <= c.plan(state, 0).action < 6
        with PlannerClient(svc.endpoint, timeout_s=0.5, keys=stranger) as bad:
            with pytest.raises(PlannerTimeout, match="refused this client's CURVE key"):
                bad.plan(state, 0)
        with PlannerClient(svc.endpoint, timeout_s=0.5) as plain:  # no keys at all
            with pytest.raises(PlannerTimeout):
                plain.plan(state, 0)
        with PlannerClient(svc.endpoint, timeout_s=5.0, keys=demo) as c:
            counters = c.stats()["counters"]
        assert counters["auth_refused"] >= 1 and counters["auth_accepted"] >= 1
        assert counters["served"] == 1
    finally:
        shut(thread, stop)


def test_per_client_in_flight_limit_longest_deadline_and_no_pickle(tmp_path):
    svc, thread, stop = start(max_in_flight=2)
    try:
        ready(svc)
        state = env.new_game("mini", seed=2)
        sock = dealer(svc.endpoint)
        try:
            slow = {"rollouts": 100_000, "depth": 10}
            for i in range(5):
                sock.send(wire.plan_request(i, state, 0, 1500.0, slow, i))
            replies = []
            while len(replies) < 5:
                assert sock.poll(10_000), "the service stopped answering"
                replies.append(wire.decode_reply(sock.recv()))
            busy = [r for r in replies if r["kind"] == "error" and r["code"] == wire.BUSY]
            assert sorted(r["id"] for r in busy) == [2, 3, 4]
            assert "at most 2" in busy[0]["reason"]
            # Longer than the longest deadline: refused at the envelope.
            sock.send(wire.plan_request(9, state, 0, wire.MAX_DEADLINE_MS + 1, {}, 0))
            assert sock.poll(5000)
            reply = wire.decode_reply(sock.recv())
            assert (reply["code"], reply["id"]) == (wire.BAD_REQUEST, 9)
            # A pickle is a bad request like any other bytes; nothing unpickles it.
            marker = tmp_path / "pwned"

            class Bomb:
                def __reduce__(self):
                    return (os.system, (f"touch {marker}",))
            sock.send(pickle.dumps(Bomb()))
            assert sock.poll(5000)
            assert wire.decode_reply(sock.recv())["code"] == wire.BAD_REQUEST
            assert not marker.exists()
        finally:
            sock.close(linger=0)
        # The client asks for no more than the longest deadline.
        with PlannerClient(svc.endpoint, timeout_s=60.0,
                           settings=MCTSConfig(rollouts=10, depth=4, seed=3)) as c:
            c.plan(state, 0)
            counters = c.stats()["counters"]
        assert counters["busy"] == 3 and counters["refused"] == 2
    finally:
        shut(thread, stop)


def test_planners_that_die_young_are_respawned_with_a_growing_delay(monkeypatch):
    svc, thread, stop = start(procs=1)
    try:
        ready(svc)
        seen = set(svc.planner_pids())
        starts = []
        os.kill(next(iter(seen)), signal.SIGKILL)  # dies; then every successor dies young
        end = time.monotonic() + 4.0
        while time.monotonic() < end:
            for pid in svc.planner_pids():
                if pid not in seen:
                    seen.add(pid)
                    starts.append(time.monotonic())
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
            time.sleep(0.01)
        gaps = [b - a for a, b in zip(starts, starts[1:])]
        # Respawned every 100 ms this would be ~40 starts; with 0.5, 1, 2 s delays it is 3.
        assert 2 <= len(starts) <= 4, starts
        assert all(g >= service_module._RESPAWN_BASE_S * 0.9 for g in gaps)
        assert gaps == sorted(gaps), gaps  # each delay at least the one before
        assert svc.counters.respawns_delayed >= len(starts) - 1
        ready(svc)  # left alone, the next one starts and serves
        with PlannerClient(svc.endpoint, timeout_s=30.0,
                           settings=MCTSConfig(rollouts=10, depth=4, seed=4)) as c:
            c.plan(env.new_game("mini", seed=4), 0)
    finally:
        shut(thread, stop)


def test_a_planner_held_past_the_deadline_is_cut_and_replaced():
    svc, thread, stop = start(procs=1, cut_after_s=0.5)
    try:
        ready(svc)
        [pid] = svc.planner_pids()
        state = env.new_game("mini", seed=5)
        sock = dealer(svc.endpoint)
        try:
            sock.send(wire.plan_request(1, state, 0, 800.0, {"rollouts": 100_000}, 1))
            wait_for(lambda: svc._in_flight, 5.0, "the request to reach the planner")
            os.kill(pid, signal.SIGSTOP)  # holds the request and never answers
            assert sock.poll(5000)
            reply = wire.decode_reply(sock.recv())
            assert (reply["id"], reply["code"]) == (1, wire.DEADLINE)
            wait_for(lambda: svc.counters.planners_cut == 1, 5.0, "the cut")
            wait_for(lambda: pid not in svc.planner_pids(), 5.0, "a replacement")
        finally:
            sock.close(linger=0)
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        ready(svc)
        with PlannerClient(svc.endpoint, timeout_s=30.0,
                           settings=MCTSConfig(rollouts=10, depth=4, seed=5)) as c:
            assert 0 <= c.plan(state, 0).action < 6
        # Cut, not crashed: replaced at once, without a respawn delay.
        assert svc.counters.respawns_delayed == 0 and svc.counters.planner_deaths == 1
    finally:
        shut(thread, stop)
