"""The planner service over real sockets (127.0.0.1, ephemeral ports) and real planner
processes: answers, refusals, deadlines, a killed planner, requests prefetched at a planner;
and the wire format's decoders."""
from __future__ import annotations

import dataclasses
import os
import signal
import threading
import time

import msgpack
import pytest
import zmq

import env
from planner_service import wire
from planner_service.client import PlannerClient, PlannerError, PlannerTimeout
from planner_service.mcts import MCTSConfig, search
from planner_service.service import PlannerService, plan_reply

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


def _running_service(procs: int):
    """A broker thread with ``procs`` ready planner processes; stopped when the generator
    is closed (the body of the fixtures below)."""
    svc = PlannerService("tcp://127.0.0.1:*", procs=procs, defaults=MCTSConfig(rollouts=30))
    thread, stop = svc.start_thread()
    try:
        with PlannerClient(svc.endpoint, timeout_s=5.0) as c:
            wait_for(lambda: c.stats()["counters"]["planners_ready"] == procs, 60.0,
                     f"{procs} planner process(es) to start")
        yield svc
    finally:
        stop.set()
        thread.join(timeout=15.0)
        assert not thread.is_alive()


@pytest.fixture(scope="module")
def service():
    yield from _running_service(2)


@pytest.fixture(scope="module")
def single():
    """One planner process holding up to two requests (the default prefetch)."""
    yield from _running_service(1)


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
    # Hot rollouts travel with the settings: the first move of mini is quiet (the agents
    # start in opposite corners), a state with a bomb beside the agent is hot.
    hot = dataclasses.replace(FAST, hot_rollouts=35)
    laid = env.step(state, [5, 0]).state
    with PlannerClient(service.endpoint, timeout_s=10.0, settings=hot) as remote:
        assert sum(remote.plan(state, 0).visits) == 20
        assert sum(remote.plan(laid, 0).visits) == 35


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


@pytest.mark.parametrize("many", [False, True])
def test_an_error_reply_without_an_id_is_raised_at_once_not_waited_out(many):
    # A service that cannot read a request's id answers with id None; plan and plan_many
    # (one code path) raise its reason at once instead of waiting for their timeout.
    ctx = zmq.Context.instance()
    fake = ctx.socket(zmq.ROUTER)
    fake.setsockopt(zmq.LINGER, 0)
    port = fake.bind_to_random_port("tcp://127.0.0.1")
    try:
        with PlannerClient(f"tcp://127.0.0.1:{port}", timeout_s=20.0) as c:
            state = env.new_game("mini", seed=0)
            t0 = time.monotonic()

            def answer():
                assert fake.poll(5000, zmq.POLLIN), "the client sent nothing"
                envelope = fake.recv_multipart()[:-1]
                fake.send_multipart(envelope + [wire.error_reply(None, wire.BAD_REQUEST,
                                                                 "unreadable request")])

            replier = threading.Thread(target=answer)
            replier.start()
            with pytest.raises(PlannerError, match="unreadable request"):
                if many:
                    c.plan_many([(state, 0), (state, 1)])
                else:
                    c.plan(state, 0)
            replier.join(10)
            assert time.monotonic() - t0 < 5.0
    finally:
        fake.close(linger=0)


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
    # Flames travel without their owners (a search never reads them).
    assert any(f.owners for f in s.flames)
    assert wire.decode_state(data) == s.replace(
        flames=tuple(f._replace(owners=0) for f in s.flames))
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


# -- prefetch: several requests outstanding at one planner ---------------------------------

# A search that holds the planner for a known time, whatever the machine's speed.
def timed(ms: float) -> dict:
    return {"rollouts": 100_000, "budget_ms": ms}


def stats_when(watcher: PlannerClient, predicate, timeout_s: float, what: str) -> dict:
    """The first ``stats`` for which ``predicate(stats)`` holds."""
    def check():
        stats = watcher.stats()
        return stats if predicate(stats) else None

    return wait_for(check, timeout_s, what)


def quiet(watcher: PlannerClient, procs: int) -> dict:
    """Stats once the pool is ready and holds no request (an earlier test's search may
    still run)."""
    return stats_when(watcher, lambda s: s["counters"]["planners_ready"] == procs
                      and not s["busy"] and s["counters"]["outstanding"] == 0,
                      60.0, "a ready, idle pool")


def receive(sock, timeout_s: float) -> dict:
    assert sock.poll(int(timeout_s * 1000), zmq.POLLIN), "no reply"
    return wire.decode_reply(sock.recv())


@pytest.fixture
def dealer():
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    yield sock
    sock.close(linger=0)


def test_two_requests_outstanding_at_one_planner_are_both_answered(single, dealer):
    state = env.new_game("mini", seed=20)
    dealer.connect(single.endpoint)
    with PlannerClient(single.endpoint, timeout_s=5.0) as watcher:
        before = quiet(watcher, 1)
        dealer.send(wire.plan_request(1, state, 0, 10_000.0, timed(500.0), 1))
        dealer.send(wire.plan_request(2, state, 0, 10_000.0, {"rollouts": 20}, 2))
        # Both at the planner, none waiting in the broker's queue.
        held = stats_when(watcher, lambda s: s["counters"]["in_flight"] == 2, 5.0,
                          "two requests at the planner")
        assert held["counters"]["queued"] == 0 and held["counters"]["outstanding"] == 2
        assert held["busy"] == before["workers"]
        first, second = receive(dealer, 10.0), receive(dealer, 10.0)
    # In the order sent: the planner takes its requests one after the other.
    assert (first["kind"], first["id"], second["kind"], second["id"]) == \
        ("result", 1, "result", 2)
    assert second["result"].simulations == 20


def test_a_planner_killed_with_two_outstanding_requests_retries_both(single, dealer):
    state = env.new_game("mini", seed=21)
    dealer.connect(single.endpoint)
    with PlannerClient(single.endpoint, timeout_s=5.0) as watcher:
        before = quiet(watcher, 1)
        dealer.send(wire.plan_request(1, state, 0, 20_000.0, timed(1000.0), 1))
        dealer.send(wire.plan_request(2, state, 0, 20_000.0, {"rollouts": 20}, 2))
        wait_for(lambda: watcher.stats()["counters"]["in_flight"] == 2, 5.0,
                 "two requests at the planner")
        os.kill(before["workers"][0], signal.SIGKILL)
        replies = [receive(dealer, 30.0), receive(dealer, 30.0)]
        after = watcher.stats()
    assert sorted((r["kind"], r["id"]) for r in replies) == [("result", 1), ("result", 2)]
    assert after["counters"]["retried"] == before["counters"]["retried"] + 2
    assert after["counters"]["planner_deaths"] == before["counters"]["planner_deaths"] + 1
    assert after["workers"] != before["workers"]


def test_a_prefetched_request_past_its_deadline_gets_deadline(single, dealer):
    state = env.new_game("mini", seed=22)
    dealer.connect(single.endpoint)
    with PlannerClient(single.endpoint, timeout_s=5.0) as watcher:
        before = quiet(watcher, 1)["counters"]
        dealer.send(wire.plan_request(1, state, 0, 10_000.0, timed(800.0), 1))
        wait_for(lambda: watcher.stats()["busy"], 5.0, "the planner busy")
        t0 = time.monotonic()
        dealer.send(wire.plan_request(2, state, 0, 200.0, {"rollouts": 20}, 2))
        refused = receive(dealer, 5.0)
        waited = time.monotonic() - t0
        # Answered at its deadline, by the broker, while the planner still searched for 1.
        assert (refused["kind"], refused["code"], refused["id"]) == ("error", "deadline", 2)
        assert "waited for a planner" in refused["reason"]
        assert 0.15 < waited < 0.6
        assert receive(dealer, 10.0)["id"] == 1
        # The planner then found request 2 out of time and said so; that answer came late.
        after = stats_when(watcher, lambda s: s["counters"]["late_replies"]
                           > before["late_replies"], 5.0, "the planner's late answer")["counters"]
    assert after["deadline_errors"] == before["deadline_errors"] + 1
    assert after["served"] == before["served"] + 1


def test_a_planner_refuses_a_request_whose_deadline_passed_before_it_started():
    payload = wire.plan_request(5, env.new_game("mini", seed=23), 0, 1000.0, {"rollouts": 5})
    outcome, reply = plan_reply(payload, time.monotonic() - 0.001, MCTSConfig())
    message = wire.decode_reply(reply)
    assert (outcome, message["code"], message["id"]) == ("deadline", "deadline", 5)
    assert "before a planner started" in message["reason"]
    outcome, reply = plan_reply(payload, time.monotonic() + 5.0, MCTSConfig())
    assert outcome == "result" and sum(wire.decode_reply(reply)["result"].visits) == 5
    outcome, reply = plan_reply(b"\xc1", time.monotonic() + 5.0, MCTSConfig())
    assert outcome == "bad_request" and wire.decode_reply(reply)["code"] == "bad_request"


def _with_field(state, index, value):
    fields = msgpack.unpackb(wire.encode_state(state), raw=False)
    fields[index] = value
    return msgpack.packb(fields, use_bin_type=True)


def test_a_state_no_game_holds_is_a_bad_request_not_an_internal_error():
    # Issue 8 item 14: a consistent state with two hidden items on one cell (or more flames
    # of one life than the board has cells) passed the decoder and failed inside the
    # compiled search, answered "internal". It is bad input, refused where it is decoded.
    s = env.new_game("mini", seed=8)
    for _ in range(12):  # flames on the board
        s = env.step(s, [5, 4]).state if s.agents[0].ammo else env.step(s, [2, 3]).state
    assert s.items and s.flames
    fields = msgpack.unpackb(wire.encode_state(s), raw=False)
    cell, code = fields[7][0], fields[7][1]
    other = (code - 6 + 1) % 3 + 6
    two_items = _with_field(s, 7, fields[7] + [cell, other])
    position, life = fields[6][0], fields[6][1]
    many_flames = _with_field(s, 6, fields[6] + [position, life] * 65)
    for state_bytes, reason in ((two_items, "two hidden items share a cell"),
                                (many_flames, "more than 64 flames of one life")):
        with pytest.raises(wire.WireError, match=reason):
            wire.decode_state(state_bytes)
        payload = wire.pack({"kind": "plan", "id": 4, "agent_id": 0, "deadline_ms": 1000.0,
                             "settings": {"rollouts": 5}, "seed": 1, "state": state_bytes})
        outcome, reply = plan_reply(payload, time.monotonic() + 5.0, MCTSConfig())
        message = wire.decode_reply(reply)
        assert (outcome, message["code"]) == ("bad_request", "bad_request"), message
        assert reason in message["reason"]
    # The JSON form: too many flames is consistent there too.
    d = env.state_to_dict(s)
    d["flames"] = d["flames"] + [d["flames"][0]] * 65
    payload = wire.pack({"kind": "plan", "id": 5, "agent_id": 0, "deadline_ms": 1000.0,
                         "settings": {"rollouts": 5}, "seed": 1, "state_json": d})
    outcome, reply = plan_reply(payload, time.monotonic() + 5.0, MCTSConfig())
    assert outcome == "bad_request" and "flames of one life" in wire.decode_reply(reply)["reason"]


def test_the_backend_is_a_private_unix_socket(single):
    if not zmq.has("ipc"):
        pytest.skip("this ZeroMQ has no ipc transport (the backend is on 127.0.0.1)")
    endpoint = single._backend_endpoint
    assert endpoint.startswith("ipc://")
    directory = os.path.dirname(endpoint[len("ipc://"):])
    assert os.stat(directory).st_mode & 0o777 == 0o700


def test_prefetch_must_be_positive():
    with pytest.raises(ValueError, match="prefetch"):
        PlannerService("tcp://127.0.0.1:*", procs=1, prefetch=0)


def test_header_decoder_checks_the_envelope_only():
    state = env.new_game("mini", seed=24)
    header = wire.decode_header(wire.plan_request(9, state, 0, 250.0, {"rollouts": 3}))
    assert (header.kind, header.id, header.deadline_ms) == ("plan", 9, 250.0)
    assert wire.decode_header(wire.stats_request(4)).kind == "stats"
    # A bad agent passes the envelope check; the planner's full decode refuses it.
    wire.decode_header(wire.plan_request(3, state, 5, 1000.0))
    with pytest.raises(wire.WireError, match="agent"):
        wire.decode_request(wire.plan_request(3, state, 5, 1000.0))
    for bad in (b"\xc1", msgpack.packb({"v": 99, "kind": "plan", "id": 1}),
                wire.pack({"kind": "dance", "id": 2}),
                wire.plan_request(6, state, 0, -1.0),
                wire.pack({"kind": "plan", "id": -1, "deadline_ms": 10.0})):
        with pytest.raises(wire.WireError):
            wire.decode_header(bad)


def test_accepted_settings_are_remembered_by_type_as_well_as_value():
    state = env.new_game("mini", seed=25)
    ok = wire.decode_request(wire.plan_request(1, state, 0, 100.0, {"rollouts": 5}))
    assert ok.config.rollouts == 5
    # 5.0 == 5 (and hashes alike), but a float is no rollout count: still refused.
    with pytest.raises(wire.WireError, match="rollouts has type float"):
        wire.decode_request(wire.plan_request(2, state, 0, 100.0, {"rollouts": 5.0}))
    assert wire.decode_request(wire.plan_request(3, state, 0, 100.0, {"rollouts": 5})) \
        .config == ok.config


def test_plan_many_keeps_several_requests_in_flight_and_answers_as_plan(service):
    # A demonstrator's games asked at once (up to `window` in flight, spread over both
    # planners) get exactly the plans one-by-one requests with the same seeds would get, in
    # request order, whatever the window.
    settings = dataclasses.replace(FAST, seed=17)
    requests = [(env.new_game("mini", seed=s), s % 2) for s in range(7)]
    with PlannerClient(service.endpoint, timeout_s=10.0, settings=settings) as one:
        expected = [one.plan(state, agent) for state, agent in requests]
    for window in (1, 3, 8):
        with PlannerClient(service.endpoint, timeout_s=10.0, settings=settings) as many:
            got = many.plan_many(requests, window=window)
        assert [(g.action, g.visits) for g in got] == [(e.action, e.visits) for e in expected]
    with PlannerClient(None, settings=settings) as local:
        assert [r.visits for r in local.plan_many(requests)] == [e.visits for e in expected]
    with PlannerClient(service.endpoint, timeout_s=10.0, settings=settings) as c:
        with pytest.raises(ValueError, match="window"):
            c.plan_many(requests, window=0)


PRE_VARIANT_SETTINGS = {"rollouts", "budget_ms", "depth", "c", "rollout_policy", "discount",
                        "policy_batch", "engine"}
"""The settings the wire knew before the named variants (from the planner engines' choice,
``engine``, on): what a planner service of that time accepts (it refuses any other as an
unknown setting)."""


def _request_settings(settings: MCTSConfig) -> dict:
    """The settings map a `PlannerClient` really sends, caught by a ROUTER standing in for
    the service (no answer: the client's short wait runs out)."""
    ctx = zmq.Context.instance()
    router = ctx.socket(zmq.ROUTER)
    router.setsockopt(zmq.LINGER, 0)
    port = router.bind_to_random_port("tcp://127.0.0.1")
    try:
        with PlannerClient(f"tcp://127.0.0.1:{port}", timeout_s=0.3, settings=settings) as c:
            with pytest.raises(PlannerTimeout):
                c.plan(env.new_game("mini", seed=3), 0)
        assert router.poll(2000, zmq.POLLIN), "the client sent nothing"
        _, payload = router.recv_multipart()
        return msgpack.unpackb(payload, raw=False)["settings"]
    finally:
        router.close(linger=0)


def test_a_client_leaves_out_the_variants_it_does_not_use_so_an_older_service_serves_it():
    sent = _request_settings(MCTSConfig(rollouts=40, depth=6))
    assert set(sent) == PRE_VARIANT_SETTINGS and sent["rollouts"] == 40
    sent = _request_settings(MCTSConfig(leaf_progress=0.5, tie_break="random",
                                        hot_rollouts=90, hot_radius=2))
    assert set(sent) == PRE_VARIANT_SETTINGS | {"leaf_progress", "tie_break", "hot_rollouts",
                                               "hot_radius"}
    assert (sent["leaf_progress"], sent["hot_radius"]) == (0.5, 2)


def test_a_variant_left_out_is_off_at_the_service_and_its_defaults_cannot_turn_one_on():
    state = env.new_game("mini", seed=25)
    # Defaults that would turn variants on (the service refuses such defaults; the decoder
    # is given them here to show that a request without a variant has it off regardless).
    request = wire.decode_request(
        wire.plan_request(1, state, 0, 100.0, wire.wire_settings(MCTSConfig(rollouts=7))),
        defaults=MCTSConfig(rollouts=30, depth=4, tie_break="random", leaf_progress=0.5,
                            hot_rollouts=60))
    assert request.config == MCTSConfig(rollouts=7)  # the client's settings, not the defaults
    on = wire.decode_request(wire.plan_request(
        2, state, 0, 100.0, wire.wire_settings(MCTSConfig(leaf_progress=0.25))))
    assert on.config.leaf_progress == 0.25
    with pytest.raises(ValueError, match="tie_break, leaf_progress are chosen by each request"):
        PlannerService("tcp://127.0.0.1:*", defaults=MCTSConfig(leaf_progress=0.5,
                                                                tie_break="random"))
