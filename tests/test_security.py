"""Security of the sockets, against real ZeroMQ sockets on 127.0.0.1: CURVE keys and the ZAP
allow-list (server, stats socket, planner service), the refusal to listen beyond loopback
without keys, the server epoch, the fixed roles and the worker cap, size caps, no pickle on
the wire, a read-only stats socket, and checkpoints kept on a resume into the same run
directory."""
from __future__ import annotations

import logging
import os
import pickle
import re
import stat
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from click.testing import CliRunner

from parameter_server import checkpoint as C
from parameter_server import protocol as P
from transport import security as S
from parameter_server.client import ServerClient, ServerError, ServerTimeout, StatsClient
from parameter_server.server import ParameterServer
from tests.test_server import ANY, WIN, make_grads, make_weights, running

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    """A key folder with two clients, and a second folder whose client no one allows."""
    root = tmp_path_factory.mktemp("keys")
    S.generate_keys(root / "run", ("worker", "stats"))
    S.generate_keys(root / "other", ("stranger",))
    return root


def stranger_keys(keys: Path) -> S.ClientKeys:
    """A well-formed key pair that knows the server's public key but is not allowed."""
    own = S.load_client_keys(keys / "other", "stranger")
    return S.ClientKeys(S.load_client_keys(keys / "run", "worker").server_public, own.public,
                        own.secret, "stranger", own.directory)


def test_keys_generate_writes_pairs_with_private_secrets_and_keeps_existing_ones(tmp_path):
    result = CliRunner().invoke(__import__("cli").main, ["keys", "generate", str(tmp_path / "k"),
                                                         "--client", "a", "--client", "b"])
    assert result.exit_code == 0, result.output
    k = tmp_path / "k"
    for name in ("server.key", "server.key_secret", "clients/a.key", "clients/a.key_secret",
                 "clients/b.key", "clients/b.key_secret"):
        assert (k / name).is_file(), name
    for secret in k.rglob("*.key_secret"):
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    assert stat.S_IMODE(k.stat().st_mode) == 0o700
    server = S.load_server_keys(k)
    assert len(server.allowed) == 2 and "secret" not in repr(server).lower().replace(
        "serverkeys", "")
    before = (k / "server.key").read_bytes()
    again = CliRunner().invoke(__import__("cli").main,
                               ["keys", "generate", str(k), "--client", "c"])
    assert again.exit_code == 0 and (k / "server.key").read_bytes() == before
    assert len(S.load_server_keys(k).allowed) == 3
    with pytest.raises(S.KeysError, match="no key pair for client 'nobody'"):
        S.load_client_keys(k, "nobody")
    with pytest.raises(S.KeysError, match="must be 1-64"):
        S.generate_keys(k, ("../evil",))
    (k / "clients" / "a.key").unlink(), (k / "clients" / "b.key").unlink()
    (k / "clients" / "c.key").unlink()
    with pytest.raises(S.KeysError, match="no client public keys"):
        S.load_server_keys(k)


def test_curve_server_serves_allowed_keys_and_refuses_and_counts_an_unknown_one(keys):
    server_keys = S.load_server_keys(keys / "run")
    worker = S.load_client_keys(keys / "run", "worker")
    stats_keys = S.load_client_keys(keys / "run", "stats")
    with running(keys=server_keys) as server:
        with ServerClient(server.endpoint, "a3c", "w", timeout_s=5, keys=worker) as c:
            w = c.register()
            assert c.push(w.version, make_grads(0), frames=20, episodes=[WIN]).accepted
        with ServerClient(server.endpoint, "a3c", "intruder", timeout_s=0.5,
                          keys=stranger_keys(keys)) as bad:
            with pytest.raises(ServerTimeout, match="refused this client's CURVE key"):
                bad.register()
        # A client without keys cannot even complete the handshake.
        with ServerClient(server.endpoint, "a3c", "plain", timeout_s=0.5) as plain:
            with pytest.raises(ServerTimeout):
                plain.register()
        # The stats socket wants a key as well.
        with StatsClient(server.stats_endpoint, timeout_s=0.5) as plain_stats:
            with pytest.raises(ServerTimeout):
                plain_stats.snapshot()
        with StatsClient(server.stats_endpoint, timeout_s=5, keys=stats_keys) as st:
            snap = st.snapshot()
        assert snap["version"] == 1 and "intruder" not in snap["workers"]
        assert snap["auth"]["accepted"] >= 1 and snap["auth"]["refused"] >= 1
        assert snap["auth"]["stats"]["accepted"] >= 1
        assert snap["refused"]["unknown-key"] == snap["auth"]["refused"] + snap["auth"][
            "stats"]["refused"]
        stranger_z85 = S.load_client_keys(keys / "other", "stranger").public.decode()
        assert stranger_z85 in snap["auth"]["refused_keys"]


def test_the_allow_list_is_the_clients_folder_as_it_is_at_each_handshake(tmp_path):
    # A client added with `keys generate --client` is let in, and one whose .key is deleted
    # is locked out, while the server runs (no restart).
    root = tmp_path / "keys"
    S.generate_keys(root, ("first",))
    server_keys = S.load_server_keys(root)
    with running(keys=server_keys) as server:
        S.generate_keys(root, ("second",))
        second = S.load_client_keys(root, "second")
        with ServerClient(server.endpoint, "a3c", "second", timeout_s=5, keys=second) as c:
            assert c.register().version >= 0
        (root / "clients" / "first.key").unlink()
        first = S.load_client_keys(root, "first")
        with ServerClient(server.endpoint, "a3c", "first", timeout_s=0.5, keys=first) as c:
            with pytest.raises(ServerTimeout, match="refused this client's CURVE key"):
                c.register()
        # An unreadable key file is left out; the others still serve.
        (root / "clients" / "broken.key").write_text("not a certificate\n")
        with ServerClient(server.endpoint, "a3c", "again", timeout_s=5, keys=second) as c:
            assert c.register().version >= 0
        snap = server.snapshot()
    assert snap["auth"]["allowed_keys"] == 1
    assert snap["auth"]["accepted"] >= 2 and snap["auth"]["refused"] >= 1


def test_binding_beyond_loopback_without_keys_is_refused_unless_insecure(caplog, keys):
    for endpoint in ("tcp://127.0.0.1:5555", "tcp://localhost:5555", "tcp://[::1]:5555",
                     "ipc:///tmp/x", "inproc://x"):
        assert S.is_loopback(endpoint), endpoint
        S.check_bind(endpoint, None, False, "test socket")
    for endpoint in ("tcp://0.0.0.0:5555", "tcp://*:5555", "tcp://10.1.2.3:5555",
                     "tcp://eth0:5555", "tcp://[::]:5555", "tcp://example.org:5555"):
        assert not S.is_loopback(endpoint), endpoint
        with pytest.raises(ValueError, match="without keys.*--insecure"):
            S.check_bind(endpoint, None, False, "test socket")
        S.check_bind(endpoint, object(), False, "test socket")  # with keys: fine
    with caplog.at_level(logging.WARNING, logger="pi_a3c.security"):
        S.check_bind("tcp://0.0.0.0:5555", None, True, "test socket")
    assert "without authentication" in caplog.text
    # The server, the stats socket and the planner service check before they bind anything.
    with pytest.raises(ValueError, match="parameter server"):
        ParameterServer(make_weights(), "tcp://0.0.0.0:*")
    with pytest.raises(ValueError, match="stats socket"):
        ParameterServer(make_weights(), ANY, stats_bind="tcp://*:*")
    from planner_service.service import PlannerService
    with pytest.raises(ValueError, match="planner service"):
        PlannerService("tcp://0.0.0.0:5600")
    result = CliRunner().invoke(__import__("cli").main,
                                ["server", "--bind", "tcp://0.0.0.0:*", "--duration", "1s"])
    assert result.exit_code != 0 and "--insecure" in result.output


def test_a_push_from_another_epoch_is_refused_and_a_pull_of_it_gets_the_weights():
    server = ParameterServer(make_weights(), ANY)
    try:
        assert 0 < server.epoch <= P.MAX_EPOCH
        grads = make_grads(0)
        old = server.epoch + 1 if server.epoch < P.MAX_EPOCH else 1
        # Same version as the server's (0), another epoch: refused, not applied.
        reply = P.decode_reply(server.handle(P.encode_push(1, "a3c", "w", 0, grads, epoch=old)))
        assert (reply.accepted, reply.reason, reply.version, reply.epoch) == (
            False, "epoch", 0, server.epoch)
        assert reply.weights is not None  # the new weights, to start over on
        assert server.version == 0 and server.snapshot()["refused"] == {"epoch": 1}
        pull = P.decode_reply(server.handle(P.encode_pull(2, "a3c", "w", 0, old)))
        assert isinstance(pull, P.WeightsReply) and pull.epoch == server.epoch
        same = P.decode_reply(server.handle(P.encode_pull(3, "a3c", "w", 0, server.epoch)))
        assert isinstance(same, P.UpToDate)
        ok = P.decode_reply(server.handle(P.encode_push(4, "a3c", "w", 0, grads,
                                                        epoch=server.epoch)))
        assert ok.accepted and server.version == 1
        # Two servers draw different epochs.
        other = ParameterServer(make_weights(), ANY)
        assert other.epoch != server.epoch
        other.close()
    finally:
        server.close()


def test_roles_are_a_fixed_set_and_new_worker_ids_are_capped():
    with pytest.raises(P.ProtocolError, match="unknown role"):
        P.encode_heartbeat(1, "hacker", "x")
    raw = P.encode_heartbeat(1, "a3c", "x")
    import msgpack
    header = msgpack.unpackb(raw[1])
    header["role"] = "column-" + "x" * 20
    with running(max_workers=2, alive_after_s=0.3) as server:
        server_ctx = zmq.Context.instance()
        sock = server_ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(server.endpoint)
        try:
            sock.send_multipart([P.HEARTBEAT, msgpack.packb(header)])
            assert sock.poll(5000)
            reply = P.decode_reply(sock.recv_multipart())
            assert isinstance(reply, P.ErrorReply) and "unknown role" in reply.reason
        finally:
            sock.close(linger=0)
        with ServerClient(server.endpoint, "a3c", "a", timeout_s=5) as a, \
                ServerClient(server.endpoint, "a3c", "b", timeout_s=5) as b, \
                ServerClient(server.endpoint, "demonstrator", "c", timeout_s=5) as c:
            a.register()
            b.register()
            with pytest.raises(ServerError, match="at most 2 workers"):
                c.register()
            a.heartbeat()
            time.sleep(0.5)  # b falls silent past alive_after_s; a speaks again
            a.heartbeat()
            assert c.register().version == 0  # b's record made room
            snap = server.snapshot()
        assert set(snap["workers"]) == {"a", "c"} and snap["forgotten_workers"] == 1
        assert snap["refused"]["too-many-workers"] == 1 and snap["refused"]["malformed"] == 1
        assert set(snap["roles"]) == {"a3c", "demonstrator"}  # no role from the stranger


def test_listening_sockets_cap_frame_sizes_and_queues_before_allocating():
    with running() as server:
        cap = server._router.getsockopt(zmq.MAXMSGSIZE)
        assert cap == P.MAX_HEADER_BYTES + 4 * server.num_params
        assert server._router.getsockopt(zmq.RCVHWM) > 0
        assert server._stats_sock.getsockopt(zmq.MAXMSGSIZE) <= 1 << 20
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(server.endpoint)
        try:
            # A frame one byte over the cap: ZeroMQ drops the connection, nothing is
            # allocated for it or handed to the server, which keeps serving others.
            sock.send_multipart([P.PUSH, b"\x80", b"\0" * (cap + 1)])
            assert not sock.poll(500)
        finally:
            sock.close(linger=0)
        with ServerClient(server.endpoint, "a3c", "honest", timeout_s=5) as c:
            w = c.register()
            assert c.push(w.version, make_grads(0)).accepted
        snap = server.snapshot()
        assert snap["version"] == 1 and snap["refused_total"] == 0


def test_the_stats_socket_is_read_only():
    with running() as server:
        sock = zmq.Context.instance().socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(server.stats_endpoint)
        try:
            for frames in (P.encode_push(1, "a3c", "w", 0, make_grads(0),
                                         epoch=server.epoch),
                           P.encode_hello(2, "a3c", "w")):
                sock.send_multipart(frames)
                assert sock.poll(5000)
                answer = P.decode_stats_reply(sock.recv_multipart())
                assert "STATS_REQUEST" in answer["error"]
        finally:
            sock.close(linger=0)
        snap = server.snapshot()
        assert snap["version"] == 0 and snap["workers"] == {}
        assert snap["refused"] == {"malformed-stats": 2}


class _Bomb:
    """Unpickling this runs a command: what pickle on the wire would let a peer do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_no_pickle_on_the_wire(tmp_path):
    # By reading the code: no pickle, nor pyzmq's pickling helpers, in any networked part.
    banned = re.compile(r"\bimport pickle\b|\bpickle\.loads?\b|recv_pyobj|send_pyobj|"
                        r"recv_serialized|cloudpickle|dill\b|torch\.load\(.*(recv|frame)")
    for package in ("parameter_server", "planner_service", "workers", "env"):
        for path in (REPO / package).rglob("*.py"):
            assert not banned.search(path.read_text()), f"{path} may unpickle"
    # And by trying: a pickle that would run a command, sent as every frame of every kind.
    marker = tmp_path / "pwned"
    bomb = pickle.dumps(_Bomb(marker))
    with running() as server:
        ctx = zmq.Context.instance()
        dealer = ctx.socket(zmq.DEALER)
        dealer.setsockopt(zmq.LINGER, 0)
        dealer.connect(server.endpoint)
        try:
            for kind in (P.HELLO, P.PUSH, P.PULL, P.REPORT, bomb):
                dealer.send_multipart([kind, bomb, bomb])
                assert dealer.poll(5000)
                assert isinstance(P.decode_reply(dealer.recv_multipart()), P.ErrorReply)
        finally:
            dealer.close(linger=0)
        with StatsClient(server.stats_endpoint, timeout_s=5):
            req = ctx.socket(zmq.REQ)
            req.setsockopt(zmq.LINGER, 0)
            req.connect(server.stats_endpoint)
            req.send_multipart([P.STATS_REQUEST, bomb])
            assert req.poll(5000) and "error" in P.decode_stats_reply(req.recv_multipart())
            req.close(linger=0)
        assert server.snapshot()["refused_total"] == 6
    assert not marker.exists()


def test_a_resume_into_the_same_run_directory_keeps_the_newer_checkpoints(tmp_path):
    with running(run_dir=tmp_path, keep_checkpoints=2) as server:
        with ServerClient(server.endpoint, "a3c", "w", timeout_s=5) as c:
            v = c.register().version
            for i in range(3):
                v = c.push(v, make_grads(i)).version
    # The final checkpoint is version 3; add 1 and 2 as if written on the way.
    ckpts = tmp_path / "checkpoints"
    final = C.latest_checkpoint(ckpts)
    assert final.name == "ckpt-000000003.pt"
    data = C.load_checkpoint(final)
    for version in (1, 2):
        C.save_checkpoint(ckpts, version, data.weights, data.optimizer, data.optimizer_layout,
                          data.counters, time.time(), keep=0)
    # Resume from version 1 into the same run directory and go on for two checkpoints.
    server = ParameterServer(make_weights(), ANY, run_dir=tmp_path, keep_checkpoints=2,
                             resume=ckpts / "ckpt-000000001.pt", tensorboard=False)
    try:
        assert server.version == 1
        moved = sorted((ckpts).glob("superseded-*/ckpt-*.pt"))
        assert [p.name for p in moved] == ["ckpt-000000002.pt", "ckpt-000000003.pt"]
        for i in range(2):
            server.handle(P.encode_push(i, "a3c", "w", server.version, make_grads(i),
                                        epoch=server.epoch))
            server.checkpoint()
    finally:
        server.close()
    # The new line is pruned as usual; the abandoned line's newer checkpoints are all kept.
    assert [p.name for p in C.list_checkpoints(ckpts)] == ["ckpt-000000002.pt",
                                                         "ckpt-000000003.pt"]
    assert C.latest_checkpoint(ckpts) == ckpts / "ckpt-000000003.pt"
    assert C.load_checkpoint(ckpts / "ckpt-000000003.pt").version == 3
    assert all(p.exists() for p in moved)


def test_pending_episodes_are_bounded_and_a_failing_reply_costs_one_request(monkeypatch):
    import parameter_server.server as server_module
    server = ParameterServer(make_weights(), ANY)  # no run directory: nothing to write to
    try:
        for i in range(50):
            server.handle(P.encode_report(i, "a3c", "w", [WIN] * 100, frames=20))
        assert server._pending_episodes == [] and server.stats.episodes == 5000
    finally:
        server.close()
    monkeypatch.setattr(server_module, "_MAX_PENDING_EPISODES", 150)
    with running(run_dir=None) as srv:
        srv.metrics = object.__new__(server_module.MetricsWriter)  # a writer that never runs
        srv.metrics_every_s = 1e9
        with ServerClient(srv.endpoint, "a3c", "w", timeout_s=5) as c:
            c.report([WIN] * 100)
            c.report([WIN] * 100)
        assert len(srv._pending_episodes) == 150 and srv.dropped_episode_rows == 50
        srv.metrics = None
    # A reply whose building fails (here: the weights snapshot) answers that request with an
    # error, and the next request is served as usual.
    with running() as srv:
        real = srv._weights_snapshot
        calls = {"n": 0}

        def flaky():
            calls["n"] += 1
            if calls["n"] == 1:
                raise MemoryError("no room for a snapshot")
            return real()
        monkeypatch.setattr(srv, "_weights_snapshot", flaky)
        with ServerClient(srv.endpoint, "a3c", "w", timeout_s=5) as c:
            with pytest.raises(ServerError, match="internal error: MemoryError"):
                c.register()
            assert c.register().version == 0
        assert srv.snapshot()["refused"]["internal-error"] == 1


def test_train_with_keys_runs_every_process_over_curve(tmp_path):
    import json
    import signal
    import subprocess
    import sys

    from parameter_server.client import read_stats
    from tests.test_train_e2e import TINY, _wait_for
    S.generate_keys(tmp_path / "keys")
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "train", "--run-dir", str(run_dir), *TINY, "--workers",
         "1", "--demonstrators", "1", "--duration", "120s", "--keys", str(tmp_path / "keys")],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    client = S.load_client_keys(tmp_path / "keys")

    def stats():
        info = run_dir / "server.json"
        if not info.exists():
            return None
        try:
            return read_stats(json.loads(info.read_text())["stats_endpoint"], 2.0, client)
        except (ServerTimeout, ValueError, KeyError):
            return None
    try:
        snap = _wait_for(lambda: (s := stats()) and all(
            s["roles"].get(r, {}).get("accepted", 0) > 0 for r in ("a3c", "demonstrator"))
            and s, 90, "updates over CURVE from both roles", proc)
        assert snap["auth"]["refused"] == 0 and snap["auth"]["accepted"] >= 2
        info = json.loads((run_dir / "server.json").read_text())
        assert info["curve"] is True
        with pytest.raises(ServerTimeout):  # the same stats socket, without a key
            read_stats(info["stats_endpoint"], 1.0)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == 0, out
