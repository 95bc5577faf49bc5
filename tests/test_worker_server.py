"""A real worker against a real parameter server over loopback TCP (the server in a thread of
this process): updates advance the version, weights come back, a lost server is reconnected."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from parameter_server.client import ServerTimeout
from parameter_server.server import ParameterServer
from workers.config import TrainConfig
from workers.model import initial_weights
from workers.worker import Worker

FAST = TrainConfig(t_max=8, rollouts=4, depth=3, timeout_s=3.0, heartbeat_s=0.5)


class ServerThread:
    """A ParameterServer serving from a background thread until `stop`."""

    def __init__(self, bind: str, run_dir, resume=None, stats_bind: str | None = None,
                 weights=None) -> None:
        weights = initial_weights(8, seed=0) if weights is None else weights
        self.server = ParameterServer(weights, bind, stats_bind, run_dir,
                                      checkpoint_every_s=0, resume=resume,
                                      tensorboard=False)
        self.endpoint = self.server.endpoint
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self.server.run, kwargs={"stop_event": self._stop}, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=20)
        assert not self._thread.is_alive(), "server thread did not stop"


@pytest.mark.parametrize("role, rollout_policy", [
    ("a3c", "random"), ("demonstrator", "random"),
    # PI-A3C-NN: MCTS rollouts with the worker's actor network (slow: a network call per
    # rollout step).
    pytest.param("demonstrator", "policy", marks=pytest.mark.slow),
])
def test_worker_updates_advance_the_server_version(tmp_path, role, rollout_policy):
    srv = ServerThread("tcp://127.0.0.1:*", tmp_path)
    try:
        worker = Worker(FAST.replace(rollout_policy=rollout_policy), role, f"{role}-t",
                        srv.endpoint, seed=1)
        summary = worker.run(max_updates=3, give_up_after_s=10)
        assert summary.updates == 3 and summary.refused == 0
        assert summary.frames > 0
        assert srv.server.version >= 3
        # The worker holds the weights of the version it last heard of (its own last push).
        assert worker.version == srv.server.version
        local = {k: v.detach().numpy() for k, v in worker.model.named_parameters()}
        served = srv.server.weights()
        assert all(np.array_equal(local[k], served[k]) for k in served)
        assert not np.array_equal(served["actor.weight"],
                                  initial_weights(8, seed=0)["actor.weight"])
    finally:
        srv.stop()


def test_worker_gives_up_within_its_bound_without_a_server():
    worker = Worker(TrainConfig(timeout_s=0.1), "a3c", "lonely", "tcp://127.0.0.1:9", seed=0)
    start = time.monotonic()
    with pytest.raises(ServerTimeout):
        worker.run(give_up_after_s=0.5)
    assert time.monotonic() - start < 15
    assert worker.summary.reconnects >= 1


def _wait_for(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.05)


def test_worker_reconnects_to_a_restarted_server(tmp_path):
    srv = ServerThread("tcp://127.0.0.1:*", tmp_path)
    endpoint = srv.endpoint
    worker = Worker(FAST.replace(timeout_s=0.5), "a3c", "a3c-r", endpoint, seed=2)
    stop = threading.Event()
    result = {}
    thread = threading.Thread(
        target=lambda: result.update(summary=worker.run(stop.is_set, give_up_after_s=30)),
        daemon=True)
    thread.start()
    try:
        _wait_for(lambda: srv.server.version >= 2, 20, "the first updates")
        srv.stop()  # the server goes away mid-training (it writes a final checkpoint)
        version = srv.server.version
        _wait_for(lambda: worker.summary.reconnects >= 1, 10, "the worker to notice")
        # Back on the same port, resumed from the run directory: the version carries on.
        srv = ServerThread(endpoint, tmp_path, resume=tmp_path)
        assert srv.server.version == version
        _wait_for(lambda: srv.server.version >= version + 2, 20, "updates after the restart")
    finally:
        stop.set()
        thread.join(timeout=20)
        srv.stop()
    assert not thread.is_alive()
    assert result["summary"].updates >= 4


def test_demonstrator_updates_teach_the_served_network_the_planner(tmp_path):
    # Learning through the real transport: after a few dozen demonstrator pushes, the
    # server's network imitates the planner on fresh planner games far better than at start
    # (with 4 rollouts against a standing opponent the planner mostly stands still too, so
    # this checks the plumbing of learning, not the planner's skill).
    from planner_service.mcts import MCTSConfig, search
    from workers.model import build_model, set_weights
    from benchmarks.single_game import collect
    from workers.rollout import Match
    from workers.update import batch_loss

    srv = ServerThread("tcp://127.0.0.1:*", tmp_path)
    try:
        Worker(FAST, "demonstrator", "demo-learn", srv.endpoint, seed=1).run(
            max_updates=60, give_up_after_s=10)
        trained = srv.server.weights()
    finally:
        srv.stop()
    settings = MCTSConfig(rollouts=FAST.rollouts, depth=FAST.depth)
    rng = np.random.default_rng(5)
    fresh = collect(Match("mini", "static", seed=9),
                    lambda x, state, me: search(state, me, settings, rng).action, t_max=40)

    def imitation(weights) -> float:
        model = build_model(8)
        set_weights(model, weights)
        return batch_loss(model, [fresh], FAST, "demonstrator", 800.0)[1].imitation

    assert imitation(trained) < 0.5 * imitation(initial_weights(8, seed=0))


def test_a_server_that_refuses_or_garbles_replies_is_retried_with_backoff(tmp_path):
    # A worker used to die on the first ServerError (an ERROR reply) or ProtocolError (a reply
    # it cannot read); only ServerTimeout was retried. Here a hostile server on the port
    # answers ERROR twice, then an unreadable reply, then goes; the real server comes up on
    # the same port and the worker, which kept reconnecting with backoff, updates it.
    import zmq

    from parameter_server import protocol as P
    from transport import BindError

    ctx = zmq.Context.instance()
    hostile = ctx.socket(zmq.ROUTER)
    hostile.setsockopt(zmq.LINGER, 0)
    hostile.bind("tcp://127.0.0.1:*")
    endpoint = hostile.getsockopt_string(zmq.LAST_ENDPOINT)
    answered = []

    def misbehave() -> None:
        try:
            while len(answered) < 3 and hostile.poll(20_000):
                identity, *frames = hostile.recv_multipart()
                seq = P.decode_request(frames).seq
                reply = (P.encode_error(seq, "I refuse") if len(answered) < 2
                         else [P.WEIGHTS, b"\xc1 not msgpack"])
                hostile.send_multipart([identity, *reply])
                answered.append(seq)
        finally:
            hostile.close(linger=0)

    thread = threading.Thread(target=misbehave, daemon=True)
    thread.start()
    worker = Worker(FAST.replace(timeout_s=2.0), "a3c", "patient", endpoint, seed=0)
    result = {}
    runner = threading.Thread(target=lambda: result.update(
        summary=worker.run(max_updates=1, give_up_after_s=60)), daemon=True)
    runner.start()
    srv = None
    try:
        thread.join(timeout=30)
        assert len(answered) == 3 and runner.is_alive(), "the worker died on a bad reply"
        deadline = time.monotonic() + 10
        while srv is None:  # the port is released by ZeroMQ's I/O thread a moment later
            try:
                srv = ServerThread(endpoint, tmp_path)
            except BindError:
                assert time.monotonic() < deadline, "the port stayed in use"
                time.sleep(0.05)
        runner.join(timeout=60)
        assert not runner.is_alive(), "the worker did not reach the real server"
        summary = result["summary"]
        assert summary.updates == 1 and summary.reconnects >= 3
    finally:
        if srv is not None:
            srv.stop()


def test_a_prelu_run_learns_its_slopes_and_a_relu_worker_is_told_it_does_not_fit(tmp_path):
    weights = initial_weights(8, seed=0, activation="prelu")
    srv = ServerThread("tcp://127.0.0.1:*", tmp_path, weights=weights)
    try:
        worker = Worker(FAST.replace(activation="prelu"), "a3c", "prelu-t", srv.endpoint,
                        seed=1)
        assert worker.run(max_updates=3, give_up_after_s=10).updates == 3
        served = srv.server.weights()
        assert not np.array_equal(served["dense_act.weight"], weights["dense_act.weight"])
        plain = Worker(FAST, "a3c", "relu-t", srv.endpoint, seed=1)
        with pytest.raises(Exception, match="unexpected.*dense_act.weight"):
            plain.run(max_updates=1, give_up_after_s=10)
    finally:
        srv.stop()
