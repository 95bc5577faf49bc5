"""The parameter server in this process (a thread), with real ZeroMQ sockets on 127.0.0.1.

Gradient application against a local torch Adam, staleness drops, NaN refusal, pull-only-when-
changed, stats kept per role, metrics files, atomic checkpoints and resume. The multi-process
tests are in test_server_processes.py.
"""
from __future__ import annotations

import csv
import json
import os
import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import zmq

from parameter_server import checkpoint as C
from parameter_server import protocol as P
from parameter_server.client import (ServerClient, ServerError, ServerTimeout, StatsClient,
                                     stats_endpoint_of)
from parameter_server.metrics import MetricsWriter, metrics_row
from parameter_server.server import NonFiniteWeights, ParameterServer
from parameter_server.stats import StatsBook, format_table
from transport import BindError

ANY = "tcp://127.0.0.1:*"
WIN = {"reward": 1.0, "length": 20, "result": "win", "suicide": False, "frames": 20}
LOSS_SUICIDE = {"reward": -1.0, "length": 8, "result": "loss", "suicide": True, "frames": 8}


def make_weights(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"conv.weight": rng.standard_normal((4, 2, 3, 3)).astype(np.float32),
            "conv.bias": rng.standard_normal(4).astype(np.float32),
            "head.weight": rng.standard_normal((3, 4)).astype(np.float32)}


def make_grads(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1000 + seed)
    return {k: rng.standard_normal(v.shape).astype(np.float32) for k, v in make_weights().items()}


@contextmanager
def running(**kwargs):
    """A server serving in a background thread; stopped and closed (bounded join) on exit."""
    kwargs.setdefault("stats_bind", ANY)
    bind = kwargs.pop("bind", ANY)
    weights = kwargs.pop("weights", make_weights())
    # In one process a port just closed is released by ZeroMQ's I/O thread a moment later.
    deadline = time.monotonic() + 10
    while True:
        try:
            server = ParameterServer(weights, bind, **kwargs)
            break
        except BindError:
            assert time.monotonic() < deadline, f"{bind} stayed in use"
            time.sleep(0.05)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server
    finally:
        server.stop()
        thread.join(timeout=10)
        assert not thread.is_alive(), "server thread did not stop"
        server.close()


def local_adam(weights, grads_seq):
    """What the server should compute: torch Adam (defaults of the paper) over separate tensors."""
    params = [torch.nn.Parameter(torch.tensor(w)) for w in weights.values()]
    opt = torch.optim.Adam(params, lr=1e-4, eps=1e-5, weight_decay=1e-5)
    for grads in grads_seq:
        for p, g in zip(params, grads.values()):
            p.grad = torch.tensor(g)
        opt.step()
    return {name: p.detach().numpy() for name, p in zip(weights, params)}


def test_pushes_apply_adam_and_bump_the_version():
    weights = make_weights()
    with running() as server, ServerClient(server.endpoint, "a3c", "w0", timeout_s=5) as c:
        hello = c.register({"pid": os.getpid()})
        assert hello.version == 0
        for name in weights:
            np.testing.assert_array_equal(hello.weights[name], weights[name])
        grads_seq = [make_grads(i) for i in range(5)]
        version = hello.version
        for grads in grads_seq:
            reply = c.push(version, grads, frames=10)
            assert reply.accepted and reply.reason is None and reply.version == version + 1
            assert reply.weights is not None  # the pusher's weights are behind after an update
            version = reply.version
        expected = local_adam(weights, grads_seq)
        for name in weights:
            np.testing.assert_allclose(reply.weights[name], expected[name], rtol=1e-6, atol=1e-7)
            assert not np.allclose(reply.weights[name], weights[name])
        reply.weights["conv.bias"][0] = 5.0  # the client hands out writable arrays it owns
        assert c.pull(version) is None  # up to date: no weights travel
        stale = c.pull(0)
        assert stale is not None and stale.version == 5
        np.testing.assert_allclose(stale.weights["head.weight"], expected["head.weight"],
                                   rtol=1e-6, atol=1e-7)
        assert c.heartbeat() == 5
        assert server.stats.workers["w0"].tally.frames == 50


def test_a_decaying_learning_rate_falls_linearly_with_the_frames_then_stays_at_zero():
    # lr_decay_frames = 50 and 10 frames a push: the k-th step (its frames are counted
    # after it is applied) runs at lr x (1 - 10k / 50), the sixth and later at 0.
    from parameter_server.server import decayed_lr

    assert decayed_lr(1.0, 30.0, 0, 60.0, None) == 0.5
    assert decayed_lr(1.0, 30.0, 90, 60.0, 100) == pytest.approx(0.1)  # the further along
    assert decayed_lr(1.0, 90.0, 0, 60.0, None) == 0.0 and decayed_lr(2.0, 5, 5, None, None) == 2.0
    weights = make_weights()
    grads_seq = [make_grads(i) for i in range(7)]
    with running(lr_decay_frames=50) as server, \
            ServerClient(server.endpoint, "a3c", "w0", timeout_s=5) as c:
        version = c.register({}).version
        lrs = []
        for grads in grads_seq:
            lrs.append(server.current_lr())
            reply = c.push(version, grads, frames=10)
            version = reply.version
        assert server.snapshot()["server"]["lr_now"] == 0.0
        assert metrics_row(server.snapshot())["charts/lr"] == 0.0  # metrics.csv shows it
    assert lrs == pytest.approx([1e-4 * (1 - k / 5) for k in range(5)] + [0.0, 0.0])
    params = [torch.nn.Parameter(torch.tensor(w)) for w in weights.values()]
    opt = torch.optim.Adam(params, lr=1e-4, eps=1e-5, weight_decay=1e-5)
    for lr, grads in zip(lrs, grads_seq):
        opt.param_groups[0]["lr"] = lr
        for p, g in zip(params, grads.values()):
            p.grad = torch.tensor(g)
        opt.step()
    for (name, expected), p in zip(weights.items(), params):
        np.testing.assert_allclose(reply.weights[name], p.detach().numpy(), rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="lr_decay_s"):
        ParameterServer(weights, ANY, lr_decay_s=0)


def test_staleness_bound_drops_old_gradients_and_counts_them():
    with running(max_staleness=1) as server:
        with ServerClient(server.endpoint, "a3c", "slow", timeout_s=5) as c:
            c.register()
            assert c.push(0, make_grads(0)).accepted          # lag 0
            assert c.push(0, make_grads(1)).accepted          # lag 1: within the bound
            dropped = c.push(0, make_grads(2))                # lag 2: dropped
            assert (dropped.accepted, dropped.reason, dropped.version) == (False, "stale", 2)
            assert dropped.weights is not None                # so the worker can catch up
            assert c.push(2, make_grads(3)).accepted
            # A version this server never had (it was restarted from an older checkpoint).
            future = c.push(99, make_grads(4))
            assert (future.accepted, future.reason) == (False, "unknown-version")
        snap = StatsClient(server.stats_endpoint, timeout_s=5).snapshot()
    assert snap["version"] == 3
    assert snap["refused"] == {"stale": 1, "unknown-version": 1}
    w = snap["workers"]["slow"]
    assert (w["pushes"], w["accepted"], w["refused"], w["max_lag"], w["last_lag"]) == (
        5, 3, 2, 2, 0)


def test_non_finite_and_misshapen_gradients_are_refused_and_weights_kept():
    with running() as server, ServerClient(server.endpoint, "a3c", "w", timeout_s=5) as c:
        before = c.register().weights
        grads = make_grads(0)
        grads["conv.bias"][2] = np.inf
        reply = c.push(0, grads)
        assert not reply.accepted and reply.reason.startswith("non-finite")
        assert reply.version == 0 and reply.weights is None
        wrong = make_grads(0)
        wrong["head.weight"] = np.zeros((4, 3), np.float32)
        reply = c.push(0, wrong)
        assert not reply.accepted and reply.reason.startswith("malformed")
        assert c.pull(0) is None
        np.testing.assert_array_equal(server.weights()["conv.bias"], before["conv.bias"])
        assert server.stats.refused == {"non-finite": 1, "malformed": 1}
        assert server.stats.workers["w"].tally.refused == 2


def test_a_malformed_request_gets_an_error_reply_not_silence():
    with running() as server:
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(server.endpoint)
        try:
            sock.send_multipart([P.PULL, b"\x93not-a-map"])
            assert sock.poll(5000), "no reply to a malformed request"
            reply = P.decode_reply(sock.recv_multipart())
            assert isinstance(reply, P.ErrorReply) and "msgpack" in reply.reason
        finally:
            sock.close(linger=0)
        assert server.stats.refused == {"malformed": 1}


def test_server_error_reply_raises_in_the_client():
    with running() as server, ServerClient(server.endpoint, "a3c", "w", timeout_s=5) as c:
        c._spec = None
        frames = P.encode_pull(c._next_seq(), "a3c", "w", 0)
        frames[1] = msgpack_with(frames[1], have_version="zero")
        with pytest.raises(ServerError, match="have_version"):
            c._request(c._seq, frames)


def msgpack_with(raw: bytes, **changes) -> bytes:
    import msgpack
    header = msgpack.unpackb(raw)
    header.update(changes)
    return msgpack.packb(header)


def test_stats_keep_roles_apart_and_render_as_a_table():
    with running() as server:
        with ServerClient(server.endpoint, "a3c", "a3c-0", timeout_s=5) as a, \
                ServerClient(server.endpoint, "demonstrator", "demo-0", timeout_s=5) as d, \
                ServerClient(server.endpoint, "evaluator", "eval-0", timeout_s=5) as e:
            a.register()
            d.register()
            a.push(0, make_grads(0), frames=28, episodes=[WIN, LOSS_SUICIDE])
            d.push(1, make_grads(1), frames=20, episodes=[WIN])
            e.report([LOSS_SUICIDE], frames=8)
        with StatsClient(server.stats_endpoint, timeout_s=5) as s:
            snap = s.snapshot()
    roles = snap["roles"]
    assert set(roles) == {"a3c", "demonstrator", "evaluator"}
    assert (roles["a3c"]["episodes"], roles["a3c"]["wins"], roles["a3c"]["suicides"]) == (2, 1, 1)
    assert roles["a3c"]["win_rate"] == 0.5 and roles["a3c"]["mean_length"] == 14.0
    assert (roles["demonstrator"]["episodes"], roles["demonstrator"]["win_rate"]) == (1, 1.0)
    assert roles["evaluator"]["suicide_rate"] == 1.0 and roles["evaluator"]["pushes"] == 0
    assert snap["frames"] == 56 and snap["version"] == 2 and snap["episodes"] == 4
    assert snap["workers"]["demo-0"]["role"] == "demonstrator"
    assert snap["workers"]["a3c-0"]["last_seen_s"] >= 0.0 and snap["workers"]["a3c-0"]["alive"]
    assert roles["a3c"]["alive_workers"] == 1
    assert snap["server"]["num_params"] == sum(w.size for w in make_weights().values())
    table = format_table(snap)
    assert "demo-0" in table and "[a3c] x1" in table and "version 2" in table


def test_odd_hello_meta_is_refused_at_decode_and_cannot_break_the_stats():
    # Bytes and NaN are not plain JSON scalars: such a HELLO is refused and counted, and
    # makes no record; the encoder refuses to send one in the first place.
    with pytest.raises(P.ProtocolError, match="only null, booleans"):
        P.encode_hello(1, "a3c", "odd", meta={"blob": b"\x00\xff"})
    header = {"v": P.PROTOCOL_VERSION, "seq": 1, "role": "a3c", "wid": "odd",
              "protocol": P.PROTOCOL_VERSION, "have_version": -1}
    ctx = zmq.Context.instance()
    with running() as server:
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(server.endpoint)
        try:
            for meta in ({"blob": b"\x00\xff"}, {"nan": float("nan")}):
                sock.send_multipart([P.HELLO, msgpack.packb({**header, "meta": meta})])
                assert sock.poll(5000), "no reply"
                assert isinstance(P.decode_reply(sock.recv_multipart()), P.ErrorReply)
        finally:
            sock.close(linger=0)
        with ServerClient(server.endpoint, "a3c", "odd", timeout_s=5) as c:
            c.register({"host": "h1", "pid": 7, "gpu": None, "load": 0.5})
        with StatsClient(server.stats_endpoint, timeout_s=5) as s:
            snap = s.snapshot()
    assert snap["workers"]["odd"]["meta"] == {"host": "h1", "pid": 7, "gpu": None, "load": 0.5}
    assert snap["refused"]["malformed"] == 2
    assert "unreadable" in StatsBook().seen("a3c", "w", {"nan": float("nan")}).meta


def test_rate_meter_and_book_with_a_hand_driven_clock():
    t = [100.0]
    book = StatsBook(clock=lambda: 5000.0 + t[0], monotonic=lambda: t[0], window_s=10.0)
    for _ in range(30):
        book.record_push("a3c", "w", 0, True)
        book.record_frames("a3c", "w", 40)
        t[0] += 0.5
        book.tick()
    snap = book.snapshot(version=30)
    assert snap["updates_per_s"] == pytest.approx(2.0)
    assert snap["frames_per_s"] == pytest.approx(80.0)
    assert snap["uptime_s"] == pytest.approx(15.0)
    assert snap["workers"]["w"]["alive"]
    restored = StatsBook(clock=lambda: 5000.0 + t[0], monotonic=lambda: t[0])
    restored.load_state(book.to_state())
    assert restored.snapshot(30)["roles"] == snap["roles"]
    assert restored.snapshot(30)["workers"] == snap["workers"]
    t[0] += 61.0
    assert not book.snapshot(30)["workers"]["w"]["alive"]


def test_metrics_csv_widens_for_a_new_role(tmp_path):
    book = StatsBook()
    writer = MetricsWriter(tmp_path, tensorboard=False)
    book.record_episodes("a3c", "w", [WIN])
    writer.write(metrics_row(book.snapshot(1)))
    book.record_episodes("demonstrator", "d", [LOSS_SUICIDE])
    writer.write(metrics_row(book.snapshot(2)))
    writer.write_episodes([(1.0, 2, "demonstrator", "d", LOSS_SUICIDE)])
    writer.close()
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert [r["version"] for r in rows] == ["1", "2"]
    assert rows[0]["a3c/win_rate"] == "1.0" and rows[0]["demonstrator/win_rate"] == ""
    assert rows[1]["demonstrator/suicide_rate"] == "1.0"
    episodes = list(csv.DictReader((tmp_path / "episodes.csv").open()))
    assert episodes == [{"time": "1.000", "version": "2", "role": "demonstrator",
                         "worker_id": "d", "reward": "-1.0", "length": "8", "result": "loss",
                         "suicide": "1", "frames": "8", "suicide_blast": "0",
                         "lapse": "0"}]


def _trained_run(run_dir, pushes: int, frames: int = 5, episodes=(WIN,), **options):
    """A first session in ``run_dir``: a server with ``options``, one A3C client pushing
    ``pushes`` gradients (`make_grads(0..)`), then the shutdown checkpoint. Its weights."""
    with running(run_dir=run_dir, **options) as server, \
            ServerClient(server.endpoint, "a3c", "w", timeout_s=5) as c:
        v = c.register().version
        for i in range(pushes):
            v = c.push(v, make_grads(i), frames=frames, episodes=list(episodes)).version
        return server.weights()


def test_checkpoint_resume_gives_same_version_weights_and_optimizer_state(tmp_path):
    run = tmp_path / "run"
    _trained_run(run, 4, metrics_every_s=0.05)
    # close() wrote the shutdown checkpoint; nothing half-written is left beside it.
    files = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert files == ["ckpt-000000004.pt"]
    with pytest.raises(ValueError, match="stopped at"):
        stats_endpoint_of(str(run))  # server.json says the server is gone
    assert (run / "metrics.csv").read_text().count("\n") >= 2
    original = ParameterServer(make_weights(), ANY, run_dir=None)
    for i in range(4):
        original._apply(make_grads(i))
    resumed = ParameterServer(make_weights(seed=7), ANY, run_dir=None, resume=run)
    try:
        assert resumed.version == 4 == original.version
        for name, w in original.weights().items():
            np.testing.assert_array_equal(resumed.weights()[name], w)
        a, b = original.optimizer_state()["state"], resumed.optimizer_state()["state"]
        for key in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(a[0][key], b[0][key])
        assert resumed.stats.roles["a3c"].episodes == 4 and resumed.stats.updates == 4
        # The next update after resuming is the one the original would have made.
        original._apply(make_grads(9))
        resumed._apply(make_grads(9))
        for name, w in original.weights().items():
            np.testing.assert_array_equal(resumed.weights()[name], w)
    finally:
        original.close()
        resumed.close()


def test_resume_refuses_a_checkpoint_of_another_model(tmp_path):
    with running(run_dir=tmp_path):
        pass
    other = {"w": np.zeros(3, np.float32)}
    with pytest.raises(ValueError, match="holds tensors"):
        ParameterServer(other, ANY, resume=tmp_path)


def test_init_from_takes_the_weights_alone_and_a_resume_goes_on_from_the_run(tmp_path):
    # A curriculum's second stage: another run's weights, but version 0, fresh Adam moments
    # and counters, and server.json saying where they came from.
    first = tmp_path / "first"
    trained = _trained_run(first, 3)
    second = tmp_path / "second"
    with running(run_dir=second, weights=make_weights(seed=7), init_from=first) as server, \
            ServerClient(server.endpoint, "a3c", "w", timeout_s=5) as c:
        assert server.version == 0 and server.stats.updates == 0
        assert server.optimizer_state()["state"] == {}  # no Adam step taken yet
        for name, w in trained.items():
            np.testing.assert_array_equal(server.weights()[name], w)
        info = json.loads((second / "server.json").read_text())["options"]
        assert info["init_from"].endswith("ckpt-000000003.pt") and info["init_version"] == 3
        v = c.register().version
        v = c.push(v, make_grads(5), frames=5).version
        after = server.weights()
    # Resuming the second run continues its own checkpoint, not the first run's weights,
    # and its server.json still says where its weights began.
    resumed = ParameterServer(make_weights(seed=7), ANY, run_dir=second, resume=second,
                              init_from=first, tensorboard=False)
    try:
        assert resumed.version == 1
        for name, w in after.items():
            np.testing.assert_array_equal(resumed.weights()[name], w)
        again = json.loads((second / "server.json").read_text())["options"]
        assert (again["init_from"], again["init_version"]) == (info["init_from"], 3)
    finally:
        resumed.close()
    other = {"w": np.zeros(3, np.float32)}
    with pytest.raises(ValueError, match="does not fit this run.s network"):
        ParameterServer(other, ANY, init_from=first)
    with pytest.raises(FileNotFoundError):
        ParameterServer(make_weights(), ANY, init_from=tmp_path / "nothing")


def test_checkpoint_write_is_atomic_when_interrupted(tmp_path, monkeypatch):
    target = tmp_path / "ckpt-000000001.pt"
    C.atomic_write_bytes(target, b"old")

    def crash(fd):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "fsync", crash)
    with pytest.raises(OSError, match="disk gone"):
        C.atomic_write_bytes(target, b"new and half-written")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt-000000001.pt"]


def test_checkpoints_are_pruned_and_the_newest_is_found(tmp_path):
    w = make_weights()
    server = ParameterServer(w, ANY)
    try:
        for v in (3, 10, 7, 12):
            C.save_checkpoint(tmp_path, v, w, server.optimizer_state(), server.layout, {}, 0.0,
                              keep=3)
    finally:
        server.close()
    assert [p.name for p in C.list_checkpoints(tmp_path)] == [
        "ckpt-000000007.pt", "ckpt-000000010.pt", "ckpt-000000012.pt"]
    assert C.load_weights(tmp_path)[0] == 12
    with pytest.raises(FileNotFoundError):
        C.resolve_checkpoint(tmp_path / "nothing")


def test_client_times_out_clearly_when_no_server_answers():
    ctx = zmq.Context.instance()
    silent = ctx.socket(zmq.ROUTER)  # bound but never answers
    silent.setsockopt(zmq.LINGER, 0)
    silent.bind(ANY)
    endpoint = silent.getsockopt_string(zmq.LAST_ENDPOINT)
    try:
        with ServerClient(endpoint, "a3c", "w", timeout_s=0.3) as c:
            with pytest.raises(ServerTimeout, match=endpoint):
                c.heartbeat()
            with pytest.raises(ServerTimeout):
                c.push(0, make_grads(0))
        with StatsClient(endpoint, timeout_s=0.3) as s, pytest.raises(ServerTimeout):
            s.snapshot()
    finally:
        silent.close(linger=0)


def test_signal_handlers_stop_the_server_and_checkpoint(tmp_path):
    import signal
    server = ParameterServer(make_weights(), ANY, run_dir=tmp_path)
    before = signal.getsignal(signal.SIGTERM)

    def send_sigterm_once_handled():
        # Only once serve_forever has installed its handler: the default would end pytest.
        deadline = time.monotonic() + 10
        while signal.getsignal(signal.SIGTERM) is before and time.monotonic() < deadline:
            time.sleep(0.01)
        if signal.getsignal(signal.SIGTERM) is not before:
            os.kill(os.getpid(), signal.SIGTERM)

    sender = threading.Thread(target=send_sigterm_once_handled, daemon=True)
    sender.start()
    started = time.monotonic()
    server.run(duration_s=20)  # returns early: the SIGTERM handler stops it
    sender.join(timeout=10)
    assert time.monotonic() - started < 15
    assert signal.getsignal(signal.SIGTERM) is before
    assert C.latest_checkpoint(tmp_path / "checkpoints") == Path(
        tmp_path / "checkpoints" / "ckpt-000000000.pt")


def test_a_client_reaches_a_server_restarted_on_the_same_port(tmp_path):
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    bind = f"tcp://127.0.0.1:{port}"
    with ServerClient(bind, "a3c", "w", timeout_s=0.5) as c:
        with running(bind=bind, stats_bind=None, run_dir=tmp_path / "a"):
            assert c.register().version == 0
            assert c.push(0, make_grads(0)).version == 1
        # The server is gone (its sockets closed without a word to the client).
        with pytest.raises(ServerTimeout, match=str(port)):
            c.heartbeat()
        with running(bind=bind, stats_bind=None, resume=tmp_path / "a"):
            assert c.heartbeat() == 1  # the rebuilt socket reaches the new server
            # Version 1 again, but computed on the first server's weights: refused by epoch,
            # and the reply brings the new server's weights and epoch.
            old = c.push(1, make_grads(1))
            assert (old.accepted, old.reason, old.version) == (False, "epoch", 1)
            assert old.weights is not None and c.epoch == old.epoch
            assert c.push(1, make_grads(1)).version == 2


def test_cli_server_takes_options_from_a_file_and_stats_reads_it(tmp_path):
    import json

    from click.testing import CliRunner

    from cli import main
    opts = tmp_path / "server.toml"
    opts.write_text('[server]\nbind = "tcp://127.0.0.1:*"\nstats-bind = "tcp://127.0.0.1:*"\n'
                    'duration = "10s"\nquiet = true\nmax_staleness = 3\n')
    run = tmp_path / "run"
    result = CliRunner().invoke(main, ["server", "--options", str(opts), "--run-dir", str(run),
                                       "--duration", "0.3s"])
    assert result.exit_code == 0, result.output
    info = json.loads((run / "server.json").read_text())
    assert info["num_params"] > 0 and info["stats_endpoint"].startswith("tcp://127.0.0.1:")
    assert info["options"]["max_staleness"] == 3 and info["options"]["lr"] == 1e-4
    assert C.load_checkpoint(run).version == 0
    bad = tmp_path / "bad.toml"
    bad.write_text("bogus = 1\n")
    result = CliRunner().invoke(main, ["server", "--options", str(bad)])
    assert result.exit_code != 0 and "bogus" in result.output

    with running(max_staleness=3) as server:
        with ServerClient(server.endpoint, "a3c", "a3c-7", timeout_s=5) as c:
            c.register()
            c.push(0, make_grads(0), frames=3, episodes=[WIN])
        result = CliRunner().invoke(main, ["stats", "--connect", server.stats_endpoint,
                                           "--json"])
        assert result.exit_code == 0, result.output
        snap = json.loads(result.output)
        assert snap["version"] == 1 and snap["server"]["max_staleness"] == 3
        table = CliRunner().invoke(main, ["stats", "--connect", server.stats_endpoint])
        assert "a3c-7" in table.output


def test_a_taken_address_fails_clearly_and_leaves_nothing_bound():
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    bind = f"tcp://127.0.0.1:{port}"
    with running() as first:
        with pytest.raises(BindError, match="in use"):
            ParameterServer(make_weights(), bind, stats_bind=first.endpoint)
    # Its router was bound before the stats bind failed; it was released, so the port is free.
    with running(bind=bind, stats_bind=None) as second:
        with ServerClient(second.endpoint, "a3c", "w", timeout_s=5) as c:
            assert c.heartbeat() == 0


def test_resume_with_the_tensors_in_another_order_moves_adam_state_with_them(tmp_path):
    weights = make_weights()
    original = ParameterServer(weights, ANY, run_dir=tmp_path)
    for i in range(3):
        original._apply(make_grads(i))
    original.checkpoint()
    reordered = dict(reversed(list(weights.items())))
    resumed = ParameterServer(reordered, ANY, resume=tmp_path)
    try:
        assert [n for n, _ in resumed.layout] == list(reordered)
        original._apply(make_grads(5))
        resumed._apply(make_grads(5))  # Adam moments must have moved with their tensors
        for name, w in original.weights().items():
            np.testing.assert_array_equal(resumed.weights()[name], w)
    finally:
        original.close()
        resumed.close()


def test_a_failing_checkpoint_is_counted_and_serving_goes_on(tmp_path):
    run = tmp_path / "run"
    with running(run_dir=run) as server:
        # A file where the checkpoint directory should be: every periodic write fails.
        (run / "checkpoints").write_text("in the way")
        server.checkpoint_every_s = 0.05
        deadline = time.monotonic() + 10
        while server.stats.errors.get("checkpoint", 0) < 2:
            assert time.monotonic() < deadline, "no failed checkpoint counted"
            time.sleep(0.02)
        with ServerClient(server.endpoint, "a3c", "w", timeout_s=5) as c:
            c.register()
            assert c.push(0, make_grads(0)).accepted  # still serving
        assert StatsClient(server.stats_endpoint, timeout_s=5).snapshot()["errors"][
            "checkpoint"] >= 2
        server.checkpoint_every_s = 300.0
        (run / "checkpoints").unlink()  # so the shutdown checkpoint can be written
    assert C.load_checkpoint(run).version == 1


def _as_received(frames):
    """Request frames as the ROUTER hands them over: buffers in writable memory of their own."""
    return [bytearray(f.tobytes()) if isinstance(f, np.ndarray) else f for f in frames]


def test_push_only_gets_an_ack_and_pull_brings_the_same_weights():
    weights = make_weights()
    grads_seq = [make_grads(i) for i in range(4)]
    with running() as server, ServerClient(server.endpoint, "a3c", "w", timeout_s=5) as c:
        held = c.register().version
        for i, grads in enumerate(grads_seq):
            reply = c.push(held, grads, frames=3, want_weights=False)
            # Accepted and counted, no weights even though the pusher is behind.
            assert reply.accepted and reply.weights is None and reply.version == i + 1
        fresh = c.pull(held)
        assert fresh is not None and fresh.version == 4
        expected = local_adam(weights, grads_seq)
        for name in weights:
            np.testing.assert_allclose(fresh.weights[name], expected[name], rtol=1e-6,
                                       atol=1e-7)
        # Lags are counted as for any push: based on version 0, applied at 0, 1, 2, 3.
        w = server.stats.workers["w"]
        assert (w.tally.frames, w.tally.max_lag, w.last_lag) == (12, 3, 3)
        # Asking for weights again gets them.
        assert c.push(4, make_grads(9)).weights is not None


def test_the_direct_kernel_call_is_bit_for_bit_optimizer_step():
    direct = ParameterServer(make_weights(), ANY)
    wrapper = ParameterServer(make_weights(), ANY)
    wrapper._direct_adam = False  # every update through optimizer.step()
    try:
        assert direct._direct_adam, "this torch has the fused CPU Adam: the direct path runs"
        for i in range(6):
            direct._apply(make_grads(i))
            wrapper._apply(make_grads(i))
        for name, w in wrapper.weights().items():
            np.testing.assert_array_equal(direct.weights()[name], w)
        a, b = direct.optimizer_state()["state"][0], wrapper.optimizer_state()["state"][0]
        for key in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(a[key], b[key])
        assert float(a["step"]) == 6.0 and direct.version == wrapper.version == 6
    finally:
        direct.close()
        wrapper.close()


def test_a_kernel_that_refuses_its_arguments_falls_back_to_optimizer_step(monkeypatch):
    import parameter_server.server as server_module

    def refuses(*args, **kwargs):
        raise TypeError("_fused_adam_() got an unexpected keyword argument 'maximize'")

    direct = ParameterServer(make_weights(), ANY)
    wrapper = ParameterServer(make_weights(), ANY)
    wrapper._direct_adam = False
    try:
        direct._apply(make_grads(0))  # the first step creates Adam's state the torch way
        wrapper._apply(make_grads(0))
        monkeypatch.setattr(server_module, "_FUSED_ADAM", refuses)
        for i in range(1, 4):
            direct._apply(make_grads(i))
            wrapper._apply(make_grads(i))
        assert not direct._direct_adam
        for name, w in wrapper.weights().items():
            np.testing.assert_array_equal(direct.weights()[name], w)
        a, b = direct.optimizer_state()["state"][0], wrapper.optimizer_state()["state"][0]
        assert float(a["step"]) == float(b["step"]) == 4.0
    finally:
        direct.close()
        wrapper.close()


def test_a_received_gradient_is_used_in_place_and_never_written():
    server = ParameterServer(make_weights(), ANY)
    try:
        grads = make_grads(0)
        frames = _as_received(P.encode_push(1, "a3c", "w", 0, grads))
        before = bytes(frames[2])
        req = P.decode_request(frames, server.wire_layout)
        tensor = server._gradient(req.grads, req.flat)
        # The kernel reads the received frame itself: no copy into the server's buffer.
        assert np.shares_memory(tensor.numpy(), req.flat)
        server._apply(req.grads, req.flat)
        assert bytes(frames[2]) == before  # Adam only read it
        # Immutable memory (bytes) and another tensor order are copied, to the same effect.
        other = ParameterServer(make_weights(), ANY)
        try:
            reordered = dict(reversed(list(grads.items())))
            wire = P.encode_push(1, "a3c", "w", 0, reordered)
            req2 = P.decode_request([*wire[:2], wire[2].tobytes()], other.wire_layout)
            assert not np.shares_memory(other._gradient(req2.grads, req2.flat).numpy(),
                                        req2.flat)
            other._apply(req2.grads, req2.flat)
            for name, w in server.weights().items():
                np.testing.assert_array_equal(other.weights()[name], w)
        finally:
            other.close()
    finally:
        server.close()


def test_a_reply_in_flight_keeps_its_version_while_later_pushes_land():
    # Replies go out zero-copy; Adam changes the live weights in place on the next push, so
    # what a reply sends must be a snapshot of its own version, shared only within it.
    server = ParameterServer(make_weights(), ANY)
    try:
        push = _as_received(P.encode_push(1, "a3c", "w", 0, make_grads(0), epoch=server.epoch))
        reply = server.handle(push)
        sent = reply[-1]
        assert isinstance(sent, np.ndarray) and not sent.flags.writeable
        assert not np.shares_memory(sent, server._flat)
        at_version_1 = sent.copy()
        assert server.handle(P.encode_pull(2, "a3c", "w", 0, server.epoch))[-1] is sent  # same version
        for i in range(3):
            server.handle(_as_received(P.encode_push(3 + i, "a3c", "w", 1, make_grads(i + 1),
                                                     epoch=server.epoch)))
        np.testing.assert_array_equal(sent, at_version_1)
        assert not np.array_equal(server._flat, at_version_1)
        ack = server.handle(_as_received(P.encode_push(9, "a3c", "w", 0, make_grads(5),
                                                       want_weights=False,
                                                       epoch=server.epoch)))
        assert len(ack) == 2  # kind and header: no weights buffer
    finally:
        server.close()


def test_client_weights_are_writable_without_a_copy_of_a_received_frame():
    from parameter_server.client import _writable
    weights = make_weights()
    wire = P.encode_weights(1, 2, weights)
    frame = bytearray(wire[2].tobytes())  # writable, as a received zmq.Frame is
    views = _writable(P.decode_reply([*wire[:2], frame], P.spec_of(weights)).weights)
    views["conv.bias"][0] = 42.0
    assert np.frombuffer(frame, np.float32)[weights["conv.weight"].size] == 42.0
    # Memory that is not writable (bytes) is copied once instead.
    copied = _writable(P.decode_reply([*wire[:2], bytes(frame)], P.spec_of(weights)).weights)
    copied["conv.bias"][1] = 7.0
    assert copied["conv.bias"][0] == 42.0 and all(a.flags.writeable for a in copied.values())
    for name, w in weights.items():
        assert copied[name].shape == w.shape


def test_stats_of_a_stopped_server_says_it_is_gone_at_once(tmp_path):
    import json

    from click.testing import CliRunner

    from cli import main
    run = tmp_path / "run"
    with running(run_dir=run, tensorboard=False) as server:
        assert stats_endpoint_of(str(run)) == server.stats_endpoint
        ok = CliRunner().invoke(main, ["stats", "--connect", str(run)])
        assert ok.exit_code == 0 and "version 0" in ok.output
    info = json.loads((run / "server.json").read_text())
    assert info["stopped_at"] is not None and info["version"] == 0
    start = time.monotonic()
    gone = CliRunner().invoke(main, ["stats", "--connect", str(run)])
    assert gone.exit_code == 1 and "stopped at" in gone.output, gone.output
    assert time.monotonic() - start < 2  # it used to wait out the 5 s timeout
    # A server killed before it could mark the file: its pid is not running.
    info["stopped_at"] = None
    child = subprocess.Popen(["true"])
    child.wait()
    info["pid"] = child.pid
    (run / "server.json").write_text(json.dumps(info))
    dead = CliRunner().invoke(main, ["stats", "--connect", str(run)])
    assert dead.exit_code == 1 and "is not running" in dead.output, dead.output


def test_stats_exits_non_zero_on_any_error():
    from click.testing import CliRunner

    from cli import main
    ctx = zmq.Context.instance()
    silent = ctx.socket(zmq.ROUTER)
    silent.setsockopt(zmq.LINGER, 0)
    silent.bind(ANY)
    endpoint = silent.getsockopt_string(zmq.LAST_ENDPOINT)
    try:
        result = CliRunner().invoke(main, ["stats", "--connect", endpoint, "--timeout", "0.3"])
        assert result.exit_code == 1 and "no stats from" in result.output
    finally:
        silent.close(linger=0)


def test_a_huge_finite_push_is_refused_by_its_norm_and_training_goes_on():
    # One push of 1e22 per element used to be applied: Adam's second moment became inf and
    # every later update moved nothing while the version counted on.
    huge = {k: np.full(v.shape, 1e22, np.float32) for k, v in make_weights().items()}
    beyond = {k: np.full(v.shape, 3e38, np.float32) for k, v in make_weights().items()}
    with running() as server:
        with ServerClient(server.endpoint, "a3c", "w", timeout_s=5) as c:
            c.register()
            for grads in (huge, beyond):  # squares overflow float32 for the second
                r = c.push(0, grads)
                assert not r.accepted and r.reason == "norm-too-large" and r.version == 0
            assert c.push(0, make_grads(0)).accepted
        state = server.optimizer.state_dict()["state"][0]
        assert torch.isfinite(state["exp_avg_sq"]).all()
        expected = local_adam(make_weights(), [make_grads(0)])
        for name, w in server.weights().items():
            np.testing.assert_allclose(w, expected[name], rtol=1e-6, atol=1e-7)
        snap = server.snapshot()
        assert snap["refused"] == {"norm-too-large": 2}
        assert snap["workers"]["w"]["refused"] == 2
    # The cap is a setting: None accepts any finite push.
    with running(max_push_norm=None) as server:
        with ServerClient(server.endpoint, "a3c", "w", timeout_s=5) as c:
            c.register()
            assert c.push(0, huge).accepted


def test_a_step_that_leaves_non_finite_weights_stops_the_server_unsaved(tmp_path):
    # lr 1e39 is finite as a double; the step it makes is not as float32.
    server = ParameterServer(make_weights(), ANY, run_dir=tmp_path, lr=1e39, tensorboard=False)
    assert server.checkpoint().name == "ckpt-000000000.pt"
    push = P.encode_push(1, "a3c", "w", 0, make_grads(0), epoch=server.epoch)
    with pytest.raises(NonFiniteWeights, match="non-finite at version 1.*ckpt-000000000"):
        server.handle(push)
    server.close()
    # No checkpoint of the broken weights: the last good one stays the newest.
    assert [p.name for p in (tmp_path / "checkpoints").iterdir()] == ["ckpt-000000000.pt"]


def _push_with_report(seq: int, episode: dict, epoch: int) -> list:
    """A PUSH whose episode report skips the client's own validation (as a buggy or hostile
    worker would send it)."""
    header = {"seq": seq, "role": "a3c", "wid": "odd", "base_version": 0, "frames": 1,
              "episodes": [episode], "want_weights": False, "epoch": epoch}
    return P.pack(P.PUSH, header, make_grads(seq))


@pytest.mark.parametrize("field, value", [("reward", 1.7e308), ("reward", -2e6),
                                          ("length", 1 << 40), ("frames", -1)])
def test_out_of_range_reports_are_refused_and_stats_keep_working(tmp_path, field, value):
    # One report with reward 1.7e308 used to be accepted: the reward sum became inf, every
    # later stats request failed ("Out of range float values are not JSON compliant") and
    # metrics.csv got inf.
    from click.testing import CliRunner

    from cli import main
    with running(run_dir=tmp_path, metrics_every_s=0.05, tensorboard=False) as server:
        bad = dict(WIN, **{field: value})
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(server.endpoint)
        try:
            replies = []
            for seq, episode in ((1, bad), (2, WIN)):
                sock.send_multipart(_push_with_report(seq, episode, server.epoch))
                assert sock.poll(5000), "no reply"
                replies.append(P.decode_reply(sock.recv_multipart()))
        finally:
            sock.close(linger=0)
        assert not replies[0].accepted and repr(field) in replies[0].reason
        assert replies[1].accepted
        result = CliRunner().invoke(main, ["stats", "--connect", server.stats_endpoint,
                                           "--json"])
        assert result.exit_code == 0, result.output
        snap = json.loads(result.output)
        assert snap["refused"] == {"malformed": 1} and snap["roles"]["a3c"]["episodes"] == 1
        time.sleep(0.2)
    assert "inf" not in (tmp_path / "metrics.csv").read_text()


def test_a_snapshot_never_fails_on_data():
    # Counters no validated report can make: the snapshot is still strict JSON.
    server = ParameterServer(make_weights(), ANY, stats_bind=ANY)
    try:
        server.stats.record_episodes("a3c", "w", [dict(WIN, reward=1.7e308)] * 2)
        snap = server.snapshot()
        assert snap["roles"]["a3c"]["mean_reward"] is None
        assert snap["roles"]["a3c"]["episodes"] == 2
        assert snap["errors"] == {"non-finite-stats": 1}
        P.encode_stats_reply(snap)  # allow_nan=False: raises on any NaN/Inf
    finally:
        server.close()


def test_a_runs_server_gets_the_configs_decay(tmp_path):
    from workers.config import TrainConfig
    from workers.launch.supervisor import make_server

    with pytest.raises(ValueError, match="lr_decay_frames"):
        TrainConfig(lr_decay_frames=0)
    server = make_server(TrainConfig(lr=1e-3, lr_decay_s=900.0, lr_decay_frames=10**6),
                         str(tmp_path))
    try:
        assert (server.lr_decay_s, server.lr_decay_frames) == (900.0, 10**6)
        assert 1e-3 * (1 - 60 / 900) < server.current_lr() < 1e-3  # decaying, by the uptime
        info = json.loads((tmp_path / "server.json").read_text())
        assert info["options"]["lr_decay_s"] == 900.0
    finally:
        server.close()


def test_a_restarted_server_takes_the_runs_training_time_where_its_checkpoint_lags(tmp_path):
    # A crash loses the training time since the newest checkpoint; the supervisor hands the
    # restarted server the run's time and when it held (uptime_at): the time axis, a
    # time-decayed lr and the server's own next checkpoint go on from there. A reading below
    # the checkpoint's own uptime changes nothing.
    run = tmp_path / "run"
    _trained_run(run, 2)
    saved = ParameterServer(make_weights(), ANY, run_dir=None, resume=run)
    try:
        checkpointed = saved.stats.uptime_offset
    finally:
        saved.close()
    read_at = time.monotonic() - 20.0  # the supervisor's reading, 20 s before this restart
    later = ParameterServer(make_weights(), ANY, run_dir=None, resume=run,
                            uptime_at=(checkpointed + 300.0, read_at), lr=1e-3,
                            lr_decay_s=640.0)
    earlier = ParameterServer(make_weights(), ANY, run_dir=None, resume=run,
                              uptime_at=(checkpointed / 2, time.monotonic()))
    try:
        total = later.stats.snapshot(later.version)["total_uptime_s"]
        assert checkpointed + 320.0 <= total < checkpointed + 330.0
        assert later.current_lr() <= 1e-3 * (1 - 320 / 640) + 1e-9  # half the decay is gone
        assert later.stats.to_state()["uptime_s"] >= checkpointed + 320.0  # its checkpoints
        assert earlier.stats.uptime_offset == checkpointed
    finally:
        later.close()
        earlier.close()


def test_a_server_resumed_from_its_runs_newest_checkpoint_takes_the_last_metrics_time(tmp_path):
    # A standalone server killed after its checkpoint (no supervisor to hand the time over;
    # systemd restarts it) trained on: its run's last metrics row holds that time, and the
    # resumed server begins there. Not from a row of a lower version, a row cut short by the
    # crash, or another run's checkpoint.
    import csv

    from parameter_server.metrics import last_row_time

    run = tmp_path / "run"
    _trained_run(run, 2, metrics_every_s=0.05)
    probe = ParameterServer(make_weights(), ANY, run_dir=None, resume=run)
    checkpointed, version = probe.stats.uptime_offset, probe.version
    probe.close()
    metrics = run / "metrics.csv"
    header = next(csv.reader(metrics.open()))
    clean = metrics.read_text()

    def with_last_row(version_s: int, seconds: float, cut: bool = False) -> None:
        cells = {c: "" for c in header} | {"version": version_s, "total_uptime_s": seconds}
        line = ",".join(str(cells[c]) for c in header)
        metrics.write_text(clean + (line[: line.index(str(seconds)) + 2] if cut else line + "\n"))

    def resumed_time(source=run) -> float:
        server = ParameterServer(make_weights(), ANY, run_dir=run, resume=source)
        try:
            # Its first row at once: a later resume never reads an abandoned line's rows.
            assert last_row_time(metrics)[0] == server.version
            return server.stats.snapshot(server.version)["total_uptime_s"]
        finally:
            server.close()  # its shutdown checkpoint saves the time it began at

    with_last_row(version, checkpointed + 100.0)
    assert checkpointed + 100.0 <= resumed_time() < checkpointed + 105.0
    newest = ParameterServer(make_weights(), ANY, run_dir=None, resume=run)
    checkpointed, version = newest.stats.uptime_offset, newest.version
    newest.close()
    clean = metrics.read_text()
    with_last_row(version - 1, checkpointed + 500.0)  # written before this checkpoint
    assert resumed_time() < checkpointed + 5.0
    with_last_row(version + 10, checkpointed + 500.0, cut=True)
    assert resumed_time() < checkpointed + 5.0
    other = tmp_path / "other"  # another run's checkpoint (ahead of this run's, so that none
    _trained_run(other, 8)      # of this run's is set aside): this run's rows say nothing of it
    with_last_row(10**6, 10**6)
    assert resumed_time(other) < 10**5


def test_metrics_time_after_and_last_row_time(tmp_path):
    from parameter_server.metrics import last_row_time
    from parameter_server.stats import metrics_time_after

    assert metrics_time_after(10.0, 4, None) == 10.0
    assert metrics_time_after(10.0, 4, (4, 30.0)) == 30.0  # no push since the checkpoint
    assert metrics_time_after(10.0, 4, (7, 30.0)) == 30.0
    assert metrics_time_after(10.0, 4, (3, 30.0)) == 10.0  # older than the checkpoint
    assert metrics_time_after(40.0, 4, (7, 30.0)) == 40.0
    path = tmp_path / "metrics.csv"
    assert last_row_time(path) is None
    path.write_text("time,version,total_uptime_s\n")
    assert last_row_time(path) is None
    path.write_text("time,version,total_uptime_s\n1.0,3,12.5\n2.0,5,17.25\n")
    assert last_row_time(path) == (5, 17.25)
    for bad in ("2.0,5\n", "2.0,x,1\n", "2.0,5,nan\n", "2.0,5,-1\n"):
        path.write_text("time,version,total_uptime_s\n1.0,3,12.5\n" + bad)
        assert last_row_time(path) == (3, 12.5), bad  # the last good row before it
    path.write_bytes(b"time,version,total_uptime_s\n1.0,3,12.5\n" + b"\0" * 200_000)
    assert last_row_time(path) == (3, 12.5)  # a power loss's tail, beyond csv's field limit
    path.write_bytes(b"time,version,total_uptime_s\n1.0,3,12.5\n2.0,9,\xff\xfe\n")
    assert last_row_time(path) == (3, 12.5)  # bytes that are no text: not a number
    path.write_text("time,version\n1.0,3\n")
    assert last_row_time(path) is None


def test_carried_uptime_goes_on_from_the_reading_to_the_servers_start():
    from parameter_server.stats import carried_uptime

    assert carried_uptime(10.0, None, 500.0) == 10.0  # a first start, or no reading yet
    assert carried_uptime(10.0, (40.0, 490.0), 500.0) == 50.0  # 10 s from reading to start
    assert carried_uptime(60.0, (40.0, 490.0), 500.0) == 60.0  # the checkpoint is ahead
    assert carried_uptime(10.0, (float("nan"), 490.0), 500.0) == 10.0
    assert carried_uptime(10.0, (float("inf"), 490.0), 500.0) == 10.0


def test_a_resumed_server_keeps_the_decay_and_its_own_learning_rate(tmp_path):
    # The schedule goes on from the frames of the sessions before (20 of 50 frames: 60%
    # of lr), and a server resumed without decay, or with another lr, steps at its own lr,
    # not at the rate the checkpoint's Adam state was saved with.
    run = tmp_path / "run"
    _trained_run(run, 2, frames=10, episodes=(), lr_decay_frames=50)
    decayed = ParameterServer(make_weights(), ANY, run_dir=None, resume=run, lr_decay_frames=50)
    plain = ParameterServer(make_weights(), ANY, run_dir=None, resume=run, lr=3e-4)
    try:
        assert decayed.current_lr() == pytest.approx(1e-4 * 0.6)
        decayed._apply(make_grads(5))
        assert decayed.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4 * 0.6)
        assert plain.optimizer.param_groups[0]["lr"] == plain.current_lr() == 3e-4
    finally:
        decayed.close()
        plain.close()
