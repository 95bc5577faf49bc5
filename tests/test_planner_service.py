"""The planner service over real sockets (127.0.0.1, ephemeral ports) and real planner
processes: answers, refusals, deadlines, a killed planner; and the wire format's decoders."""
from __future__ import annotations

import os
import signal
import time

import msgpack
import pytest
import zmq

import env
from planner_service import wire
from planner_service.client import PlannerClient, PlannerError, PlannerTimeout
from planner_service.mcts import MCTSConfig, search
from planner_service.service import PlannerService

FAST = MCTSConfig(rollouts=20, depth=5, seed=11)
# Long enough to still be planning when the test acts, short enough to end on its own.
SLOW = MCTSConfig(rollouts=100_000, depth=10)


def wait_for(predicate, timeout_s: float, what: str):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.fixture(scope="module")
def service():
    svc = PlannerService("tcp://127.0.0.1:*", procs=2, defaults=MCTSConfig(rollouts=30))
    thread, stop = svc.start_thread()
    try:
        with PlannerClient(svc.endpoint, timeout_s=5.0) as c:
            wait_for(lambda: c.stats()["counters"]["planners_ready"] == 2, 60.0,
                     "two planner processes to start")
        yield svc
    finally:
        stop.set()
        thread.join(timeout=15.0)
        assert not thread.is_alive()


def raw_request(endpoint: str, payload: bytes, timeout_s: float = 5.0) -> dict:
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    try:
        sock.send(payload)
        assert sock.poll(int(timeout_s * 1000), zmq.POLLIN), "no reply"
        return msgpack.unpackb(sock.recv(), raw=False)
    finally:
        sock.close(linger=0)


def test_service_answers_as_the_local_planner_does(service):
    state = env.new_game("mini", seed=1)
    with PlannerClient(service.endpoint, timeout_s=10.0, settings=FAST) as remote, \
            PlannerClient(None, settings=FAST) as local:
        for agent_id in (0, 1):
            r, l = remote.plan(state, agent_id), local.plan(state, agent_id)
            assert (r.action, r.visits, r.q_values) == (l.action, l.visits, l.q_values)
            assert sum(r.visits) == 20 and r.simulated_steps > 0
    with PlannerClient(service.endpoint, timeout_s=10.0, settings=FAST, as_json=True) as js:
        assert js.plan(state, 0).visits == search(state, 0, FAST, js_seed(FAST)).visits


def js_seed(settings: MCTSConfig) -> int:
    """The seed a fresh client with ``settings`` sends with its first request."""
    import numpy as np

    return int(np.random.default_rng(settings.seed).integers(0, 2**63))


def test_a_req_socket_client_is_answered_behind_its_envelope(service):
    sock = zmq.Context.instance().socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(service.endpoint)
    try:
        sock.send(wire.plan_request(1, env.new_game("mini", seed=3), 1, 5000.0, {"rollouts": 5}))
        assert sock.poll(5000, zmq.POLLIN), "no reply"
        reply = wire.decode_reply(sock.recv())
        assert reply["kind"] == "result" and sum(reply["result"].visits) == 5
    finally:
        sock.close(linger=0)


def test_malformed_requests_get_errors_and_the_service_keeps_serving(service):
    state = env.new_game("mini", seed=2)
    good = wire.plan_request(7, state, 0, 5000.0, {"rollouts": 5})
    bad = [
        b"\xc1 not msgpack",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"v": 99, "kind": "plan", "id": 1}),
        msgpack.packb({"v": wire.VERSION, "kind": "dance", "id": 2}),
        wire.plan_request(3, state, 5, 1000.0),                         # no such agent
        wire.plan_request(4, state, 0, 1000.0, {"rollouts": 0}),        # refused by MCTSConfig
        wire.plan_request(5, state, 0, 1000.0, {"temperature": 1.0}),   # unknown setting
        wire.plan_request(6, state, 0, -1.0),                           # bad deadline
        wire.plan_request(8, state, 0, 1000.0, {"rollout_policy": "policy"}),
        wire.pack({"kind": "plan", "id": 9, "agent_id": 0, "deadline_ms": 100.0,
                   "state": b"\x93\x01\x02\x03"}),                      # truncated state
    ]
    with PlannerClient(service.endpoint, timeout_s=5.0) as c:
        refused_before = c.stats()["counters"]["refused"]
    for payload in bad:
        reply = raw_request(service.endpoint, payload)
        assert reply["kind"] == "error" and reply["code"] == wire.BAD_REQUEST, reply
        assert reply["reason"]
    assert raw_request(service.endpoint, bad[4])["id"] == 3  # the id is echoed when readable
    reply = raw_request(service.endpoint, good)
    assert reply["kind"] == "result" and reply["id"] == 7
    with PlannerClient(service.endpoint, timeout_s=5.0) as c:
        assert c.stats()["counters"]["refused"] == refused_before + len(bad) + 1


def test_deadlines_give_clear_errors_not_hangs(service):
    state = env.new_game("mini", seed=3)
    with PlannerClient(service.endpoint, timeout_s=10.0, settings=SLOW) as c:
        t0 = time.monotonic()
        with pytest.raises(PlannerTimeout, match="deadline"):
            c.plan(state, 0, deadline_s=0.3)
        assert time.monotonic() - t0 < 2.0
        # The planner that ran out of time is free again: a small request is served.
    with PlannerClient(service.endpoint, timeout_s=10.0, settings=FAST) as c:
        assert c.plan(state, 0).simulations == 20


def test_a_queued_request_past_its_deadline_is_refused(service):
    state = env.new_game("mini", seed=4)
    busy = [PlannerClient(service.endpoint, timeout_s=5.0, settings=SLOW) for _ in range(2)]
    try:
        for c in busy:  # occupy both planners for 1.5 s
            c._socket.send(wire.plan_request(1, state, 0, 1500.0, c._settings_wire, 0))
        with PlannerClient(service.endpoint, timeout_s=5.0, settings=FAST) as c:
            wait_for(lambda: len(c.stats()["busy"]) == 2, 5.0, "both planners busy")
            with pytest.raises(PlannerTimeout, match="waited for a planner"):
                c.plan(state, 0, deadline_s=0.2)
    finally:
        for c in busy:
            c.close()


def test_service_survives_the_kill_of_a_planner(service):
    state = env.new_game("mini", seed=5)
    with PlannerClient(service.endpoint, timeout_s=30.0, settings=FAST) as c:
        before = c.stats()
        victim = before["workers"][0]
        os.kill(victim, signal.SIGKILL)
        # Requests keep being answered while the replacement starts, and after.
        for _ in range(3):
            assert c.plan(state, 0).simulations == 20
        after = wait_for(lambda: (lambda s: s if s["counters"]["planners_ready"] == 2
                                  and victim not in s["workers"] else None)(c.stats()),
                         60.0, "the replacement planner")
        assert after["counters"]["planner_deaths"] == before["counters"]["planner_deaths"] + 1


def test_a_request_being_planned_when_its_planner_dies_is_retried(service):
    state = env.new_game("mini", seed=6)
    long = MCTSConfig(rollouts=100_000, budget_ms=1500.0)
    with PlannerClient(service.endpoint, timeout_s=5.0) as watcher, \
            PlannerClient(service.endpoint, timeout_s=30.0, settings=long) as c:
        wait_for(lambda: watcher.stats()["counters"]["planners_ready"] == 2, 60.0,
                 "two planners")
        # An earlier test's long search may still occupy a planner; the one we kill must be
        # the one planning our request, so start from an idle pool.
        wait_for(lambda: not watcher.stats()["busy"], 30.0, "an idle pool")
        retried = watcher.stats()["counters"]["retried"]
        c._socket.send(wire.plan_request(42, state, 0, 20_000.0, c._settings_wire, 0))
        busy = wait_for(lambda: watcher.stats()["busy"], 5.0, "a busy planner")
        os.kill(busy[0], signal.SIGKILL)
        assert c._socket.poll(20_000, zmq.POLLIN)
        reply = wire.decode_reply(c._socket.recv())
        assert reply["kind"] == "result" and reply["id"] == 42
        assert watcher.stats()["counters"]["retried"] == retried + 1


def test_client_times_out_without_a_service():
    ctx = zmq.Context.instance()
    probe = ctx.socket(zmq.ROUTER)
    port = probe.bind_to_random_port("tcp://127.0.0.1")
    probe.close(linger=0)  # a port nobody listens on now
    with PlannerClient(f"tcp://127.0.0.1:{port}", timeout_s=0.3) as c:
        t0 = time.monotonic()
        with pytest.raises(PlannerTimeout, match="no reply"):
            c.plan(env.new_game("mini", seed=0), 0)
        assert time.monotonic() - t0 < 2.0


def test_local_client_honours_deadlines_and_refuses_remote_policy():
    state = env.new_game("mini", seed=7)
    with PlannerClient(None, settings=SLOW) as c:
        with pytest.raises(PlannerTimeout):
            c.plan(state, 0, deadline_s=0.05)
    with pytest.raises(ValueError, match="policy"):
        PlannerClient("tcp://127.0.0.1:1", settings=MCTSConfig(rollout_policy="policy"))
    with pytest.raises(PlannerError):
        PlannerClient(None).stats()


# -- the wire format alone -----------------------------------------------------------------


def test_compact_state_round_trips_and_is_validated():
    s = env.new_game("mini", seed=8)
    for _ in range(12):  # a few steps so that bombs and flames exist
        s = env.step(s, [5, 4]).state if s.agents[0].ammo else env.step(s, [2, 3]).state
    data = wire.encode_state(s)
    assert wire.decode_state(data) == s
    assert len(data) < len(msgpack.packb(env.state_to_dict(s)))
    fields = msgpack.unpackb(data, raw=False)
    for index, value in [(0, "chess"), (3, b"\x00" * 10), (3, b"\x63" * 64), (4, [1, 2]),
                         (2, -1), (5, [0, 5, 2, 0, 7])]:
        broken = list(fields)
        broken[index] = value
        with pytest.raises(wire.WireError):
            wire.decode_state(msgpack.packb(broken, use_bin_type=True))
    inconsistent = list(fields)
    inconsistent[4] = [9] + fields[4][1:]  # agent 0 moved in the list, not on the board
    with pytest.raises(wire.WireError, match="inconsistent"):
        wire.decode_state(msgpack.packb(inconsistent, use_bin_type=True))


def test_reply_decoder_validates():
    result = search(env.new_game("mini", seed=9), 0, FAST, 0)
    assert wire.decode_reply(wire.result_reply(3, result))["result"] == result
    assert wire.decode_reply(wire.error_reply(None, wire.DEADLINE, "late"))["code"] == "deadline"
    for bad in (b"", wire.pack({"kind": "result", "id": 1, "result": {"action": 1}}),
                wire.pack({"kind": "error", "id": 1, "code": "nope", "reason": "x"})):
        with pytest.raises(wire.WireError):
            wire.decode_reply(bad)


def test_request_decoder_raises_only_wire_errors_on_corrupted_input():
    from hypothesis import given, settings, strategies as st

    state = env.new_game("mini", seed=10)
    good = [wire.plan_request(1, state, 0, 100.0, {"rollouts": 3}),
            wire.plan_request(2, state, 1, 100.0, {}, 5, as_json=True)]

    @settings(max_examples=150, deadline=None)
    @given(st.sampled_from(good), st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)),
                                            min_size=1, max_size=4))
    def corrupted(payload, edits):
        data = bytearray(payload)
        for where, value in edits:
            data[where % len(data)] = value
        try:
            request = wire.decode_request(bytes(data))
        except wire.WireError:
            return
        if not isinstance(request, int):  # what passes is a valid, consistent request
            assert 0 <= request.agent_id < len(request.state.agents)
            assert not env.state.is_consistent(request.state)

    corrupted()
