"""Issue 21's probes, each as a test against real sockets on 127.0.0.1 (and real server
processes where the failure was a dead process): a hostile HELLO, housekeeping that fails,
a close() whose metrics cannot be written, duplicated pushes, junk with fresh worker ids,
damaged checkpoints and what ZeroMQ refuses before a message exists. Figures are printed
(``pytest -s``) for docs/reliability.md."""
from __future__ import annotations

import signal
import socket
import statistics
import struct
import time
import zipfile

import msgpack
import numpy as np
import pytest
import zmq

from parameter_server import checkpoint as C
from parameter_server import protocol as P
from parameter_server.client import ServerClient, StatsClient
from parameter_server.server import ParameterServer
from tests.test_server import ANY, WIN, make_grads, make_weights, running
from tests.test_server_processes import free_port, start_server, stop
from transport import security as S


def _dealer(endpoint: str) -> zmq.Socket:
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    return sock


def _ask(sock: zmq.Socket, frames: list, timeout_ms: int = 10_000) -> P.Reply:
    sock.send_multipart(frames, copy=False)
    assert sock.poll(timeout_ms), "no reply within the timeout"
    return P.decode_reply(sock.recv_multipart())


def _nested(depth: int) -> dict:
    """A meta map whose one value is a list nested ``depth`` deep (one byte a level)."""
    inner: list = [1]
    for _ in range(depth - 1):
        inner = [inner]
    return {"a": inner}


# -- 1. a hostile HELLO, and housekeeping that fails ----------------------------------------


def test_a_hello_nested_900_deep_is_refused_and_the_server_keeps_serving(tmp_path):
    run = tmp_path / "run"
    server, info = start_server(run, f"tcp://127.0.0.1:{free_port()}",
                                f"tcp://127.0.0.1:{free_port()}")
    try:
        header = {"v": P.PROTOCOL_VERSION, "seq": 1, "role": "a3c", "wid": "deep",
                  "protocol": P.PROTOCOL_VERSION, "have_version": -1, "meta": _nested(900)}
        raw = msgpack.packb(header)
        sock = _dealer(info["endpoint"])
        try:
            reply = _ask(sock, [P.HELLO, raw])
        finally:
            sock.close(linger=0)
        assert isinstance(reply, P.ErrorReply) and "meta" in reply.reason
        time.sleep(1.0)  # five metrics writes (--metrics-every 0.2) with it in the book
        assert server.poll() is None, server.stderr.read()
        with ServerClient(info["endpoint"], "a3c", "honest", timeout_s=20) as c:
            w = c.register({"pid": 1})
            for i in range(3):
                assert c.push(w.version + i, {k: np.zeros_like(v) for k, v in
                                              w.weights.items()}, want_weights=False).accepted
        with StatsClient(info["stats_endpoint"], timeout_s=10) as st:
            snap = st.snapshot()
        assert snap["version"] == 3 and "deep" not in snap["workers"]
        assert snap["refused"]["malformed"] == 1 and not snap["errors"]
        print(f"\nFIGURE nested HELLO: {len(raw)} bytes, meta {900} deep: refused "
              f"({reply.reason[:60]}...), server alive, then 3 updates applied")
    finally:
        assert stop(server) == 0
    assert C.load_checkpoint(run).version == 3


def test_no_housekeeping_error_ends_the_serving_loop(monkeypatch, tmp_path):
    with running(run_dir=tmp_path / "run", metrics_every_s=0.05, checkpoint_every_s=0.05,
                 tensorboard=False) as server:
        def broken(*_a, **_k):
            raise RecursionError("maximum recursion depth exceeded")
        monkeypatch.setattr(server.metrics, "write", broken)
        monkeypatch.setattr(server.stats, "to_state", lambda: {}["no such counter"])
        time.sleep(0.5)
        with ServerClient(server.endpoint, "a3c", "w", timeout_s=10) as c:
            w = c.register()
            assert c.push(w.version, make_grads(0)).accepted
        with StatsClient(server.stats_endpoint, timeout_s=10) as st:
            snap = st.snapshot()
    assert snap["version"] == 1
    assert snap["errors"]["metrics"] >= 2 and snap["errors"]["checkpoint"] >= 2


# -- 2. the final checkpoint does not depend on the metrics --------------------------------


def test_sigterm_checkpoints_even_when_episodes_csv_cannot_be_written(tmp_path):
    run = tmp_path / "run"
    server, info = start_server(run, f"tcp://127.0.0.1:{free_port()}",
                                f"tcp://127.0.0.1:{free_port()}", "--metrics-every", "3600")
    try:
        with ServerClient(info["endpoint"], "a3c", "w", timeout_s=20) as c:
            w = c.register()
            zeros = {k: np.zeros_like(v) for k, v in w.weights.items()}
            (run / "episodes.csv").unlink()
            (run / "episodes.csv").mkdir()  # root ignores modes; a directory cannot be appended
            for i in range(7):
                assert c.push(w.version + i, zeros, frames=5, episodes=[WIN],
                              want_weights=False).accepted
    finally:
        code = stop(server)
    err = server.stderr.read()
    assert code == 0, err
    assert C.load_checkpoint(run).version == 7  # nothing lost
    assert "on close, could not finish: metrics (IsADirectoryError" in err, err


# -- 4. pushes are idempotent -------------------------------------------------------------


def test_the_same_push_sent_five_times_is_applied_once():
    with running() as server:
        sock = _dealer(server.endpoint)
        try:
            welcome = _ask(sock, P.encode_hello(1, "a3c", "w"))
            push = P.encode_push(2, "a3c", "w", welcome.version, make_grads(0), frames=40,
                                 episodes=[WIN], want_weights=False, epoch=welcome.epoch)
            replies = [_ask(sock, push) for _ in range(5)]
            later = _ask(sock, P.encode_push(3, "a3c", "w", 1, make_grads(1),
                                             want_weights=False, epoch=welcome.epoch))
        finally:
            sock.close(linger=0)
        assert [r.accepted for r in replies] == [True, False, False, False, False]
        assert {r.reason for r in replies[1:]} == {"duplicate"} and later.accepted
        # A new client of the same worker (a restart) says HELLO and numbers from 1 again.
        with ServerClient(server.endpoint, "a3c", "w", timeout_s=5) as again:
            w = again.register()
            assert again.push(w.version, make_grads(2)).accepted
        snap = server.snapshot()
    assert snap["version"] == 3 and snap["refused"] == {"duplicate": 4}
    assert snap["frames"] == 40 and snap["episodes"] == 1  # counted once, not five times
    assert snap["workers"]["w"]["accepted"] == 3 and snap["workers"]["w"]["refused"] == 4


# -- 5. bounds that cannot be bypassed ----------------------------------------------------


def test_malformed_pushes_with_fresh_worker_ids_make_no_records():
    weights = make_weights()
    with running(max_workers=8) as server:
        sock = _dealer(server.endpoint)
        try:
            honest = _ask(sock, P.encode_hello(1, "a3c", "honest"))
            bad = {k: np.zeros(np.size(v) + 1, np.float32) for k, v in weights.items()}
            for i in range(2000):  # wrong shapes, each from a new id
                sock.send_multipart(P.encode_push(1, "a3c", f"junk-{i}", 0, bad), copy=False)
            got = 0
            while got < 2000 and sock.poll(10_000):
                sock.recv_multipart()
                got += 1
            assert got == 2000
            ok = _ask(sock, P.encode_push(2, "a3c", "honest", 0, make_grads(0),
                                          epoch=honest.epoch))
        finally:
            sock.close(linger=0)
        snap = server.snapshot()
    assert ok.accepted and set(snap["workers"]) == {"honest"}
    assert snap["refused"] == {"malformed": 2000}


# -- 6. checkpoint integrity --------------------------------------------------------------


def _flip_a_bit_in_a_weight(path) -> None:
    """Flip one exponent bit of the first float of the first weight tensor in the archive
    (the zip member stays the same size, only its CRC no longer matches)."""
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        members = [i for i in archive.infolist() if "/data/" in i.filename]
    info = max(members, key=lambda i: i.file_size)  # the weights/moments, not a scalar
    head = info.header_offset
    name_len, extra_len = struct.unpack("<HH", data[head + 26:head + 30])
    data[head + 30 + name_len + extra_len + 3] ^= 0x40
    path.write_bytes(bytes(data))


def _server_with_checkpoints(run, versions: int) -> list:
    """A server that made ``versions`` updates with a checkpoint after each; their paths."""
    server = ParameterServer(make_weights(), ANY, None, run, checkpoint_every_s=0,
                             tensorboard=False, keep_checkpoints=0)
    paths = []
    try:
        for i in range(versions):
            server.handle(P.encode_push(i + 1, "a3c", "w", i, make_grads(i), epoch=server.epoch))
            paths.append(server.checkpoint())
    finally:
        server._closed = True  # no final checkpoint: the test damages the newest on disk
        server._close_monitors()
        server._router.close(linger=0)
    return paths


def test_a_flipped_bit_or_a_truncated_newest_checkpoint_is_refused_and_the_last_good_used(
        tmp_path, caplog):
    run = tmp_path / "run"
    paths = _server_with_checkpoints(run, 3)
    _flip_a_bit_in_a_weight(paths[2])
    with pytest.raises(C.DamagedCheckpoint, match="fails its CRC-32 check"):
        C.load_checkpoint(paths[2])
    paths[1].write_bytes(paths[1].read_bytes()[:-4000])  # truncated
    with pytest.raises(C.DamagedCheckpoint, match="not a PyTorch archive|damaged"):
        C.load_checkpoint(paths[1])
    # --resume of the run directory: the newest that passes, with a warning per skipped one.
    with caplog.at_level("WARNING", logger="parameter_server"):
        resumed = ParameterServer(make_weights(), ANY, None, run, resume=run,
                                  checkpoint_every_s=0, tensorboard=False, keep_checkpoints=0)
    try:
        assert resumed.version == 1
        assert sum("skipping a damaged checkpoint" in r.message for r in caplog.records) == 2
        resumed.handle(P.encode_push(1, "a3c", "w", 1, make_grads(7), epoch=resumed.epoch))
    finally:
        resumed.close()
    # The damaged files were set aside, not pruned or loaded; every checkpoint now in the
    # run passes its checks (the damage was never saved again).
    left = C.list_checkpoints(run / "checkpoints")
    assert [C.load_checkpoint(p).version for p in left] == [1, 2]
    aside = list((run / "checkpoints").glob("superseded-*/ckpt-*.pt"))
    assert sorted(p.name for p in aside) == [paths[1].name, paths[2].name]
    with pytest.raises(C.DamagedCheckpoint):
        C.load_checkpoint(aside[0].parent)


# -- 8. what is refused before a message is counted ---------------------------------------


def test_junk_connections_failed_handshakes_and_oversized_frames_are_counted(tmp_path):
    root = tmp_path / "keys"
    S.generate_keys(root, ("worker",))
    keys = S.load_server_keys(root)
    with running(keys=keys) as server:
        host, port = server.endpoint.rsplit("//", 1)[1].rsplit(":", 1)
        for _ in range(3):  # junk TCP: not even a ZMTP greeting
            with socket.create_connection((host, int(port)), timeout=5) as junk:
                junk.sendall(b"GET / HTTP/1.0\r\n\r\n" + b"\xff" * 64)
                time.sleep(0.05)
        plain = _dealer(server.endpoint)  # NULL mechanism against a CURVE server
        time.sleep(0.3)
        plain.close(linger=0)
        with ServerClient(server.endpoint, "a3c", "w", timeout_s=10,
                          keys=S.load_client_keys(root, "worker")) as c:
            c.register()
        big = zmq.Context.instance().socket(zmq.DEALER)
        big.setsockopt(zmq.LINGER, 0)
        S.secure_client_socket(big, S.load_client_keys(root, "worker"))
        big.connect(server.endpoint)
        big.send_multipart([P.PUSH, b"\x80", b"\0" * (server._router.getsockopt(
            zmq.MAXMSGSIZE) + 1)])
        time.sleep(0.5)
        big.close(linger=0)
        with StatsClient(server.stats_endpoint, timeout_s=10,
                         keys=S.load_client_keys(root, "worker")) as st:
            deadline = time.monotonic() + 10
            while True:
                snap = st.snapshot()
                conn = snap["connections"]
                if conn["disconnected"] >= 5 or time.monotonic() > deadline:
                    break
                time.sleep(0.1)
    from parameter_server.stats import format_table
    assert f"connections: accepted {conn['accepted']}, " in format_table(snap)
    assert conn["accepted"] >= 6 and conn["handshakes"] >= 2
    assert conn["handshake_failed"]["protocol"] >= 1  # the NULL client
    assert conn["disconnected"] >= 5 and conn["without_handshake"] >= 4
    print(f"\nFIGURE before a message: {conn}")


def test_a_monitor_stops_at_once_when_its_socket_stops_being_monitored():
    """libzmq tells a monitor it stopped only if it asked for that event; without it every
    server's stop waited out the reader's 5 s bound, twice."""
    from transport.monitor import STOP_TIMEOUT_S, ConnectionCounters

    sock = zmq.Context.instance().socket(zmq.ROUTER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.bind("tcp://127.0.0.1:*")
    try:
        counters = ConnectionCounters(sock)
        peer = _dealer(sock.getsockopt_string(zmq.LAST_ENDPOINT))
        deadline = time.monotonic() + 5
        while counters.accepted < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        peer.close(linger=0)
        began = time.monotonic()
        counters.close(sock)
        took = time.monotonic() - began
        assert not counters._thread.is_alive()
        assert took < STOP_TIMEOUT_S / 5, took
        assert counters.accepted == 1
    finally:
        sock.close(linger=0)


# -- 5. stats polling stays off the gradient path -----------------------------------------

LOAD = """
import json, sys, threading, time
import numpy as np, zmq
from parameter_server import protocol as P
info = json.load(open(sys.argv[1]))
mode, seconds = sys.argv[2], float(sys.argv[3])
ctx = zmq.Context.instance()
if mode == "table":  # a thousand worker records, made by heartbeats (tiny replies)
    s = ctx.socket(zmq.DEALER); s.connect(info["endpoint"])
    for i in range(int(sys.argv[4])):
        s.send_multipart(P.encode_heartbeat(1, "a3c", f"idle-{i}"))
    for i in range(int(sys.argv[4])):
        assert s.poll(30000); s.recv_multipart()
    print(json.dumps({"made": int(sys.argv[4])}))
elif mode == "push":  # one pusher at full rate, real-size gradients, acknowledgements only
    s = ctx.socket(zmq.DEALER); s.connect(info["endpoint"])
    grads = {n: np.full(sh, 1e-4, np.float32) for n, sh in info["layout"]}
    welcome = P.decode_reply(s.send_multipart(P.encode_hello(1, "a3c", "pusher")) or
                             (s.poll(30000) and s.recv_multipart()))
    seq, version, accepted = 1, welcome.version, 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        seq += 1
        s.send_multipart(P.encode_push(seq, "a3c", "pusher", version, grads,
                                       want_weights=False, epoch=welcome.epoch), copy=False)
        assert s.poll(30000), "push timed out"
        r = P.decode_reply(s.recv_multipart())
        accepted += r.accepted
        version = r.version
    print(json.dumps({"accepted": accepted, "per_s": accepted / seconds}))
else:  # stats pollers at full rate: raw REQ sockets, replies not even parsed
    n, stop, counts = int(sys.argv[4]), time.monotonic() + seconds, []
    def poll():
        r = ctx.socket(zmq.REQ); r.connect(info["stats_endpoint"]); got = 0
        while time.monotonic() < stop:
            r.send_multipart(P.encode_stats_request())
            if not r.poll(30000):
                break
            r.recv_multipart(); got += 1
        counts.append(got)
    threads = [threading.Thread(target=poll) for _ in range(n)]
    [t.start() for t in threads]; [t.join() for t in threads]
    print(json.dumps({"replies": sum(counts)}))
"""


@pytest.mark.slow  # nine timed 3 s runs against a server with 1,000 worker records
def test_eight_stats_pollers_keep_updates_per_s_at_least_080_of_a_run_without_them(tmp_path):
    import json
    import subprocess
    import sys

    from tests.test_server_processes import REPO, env

    run = tmp_path / "run"
    server, _ = start_server(run, f"tcp://127.0.0.1:{free_port()}",
                             f"tcp://127.0.0.1:{free_port()}", "--max-workers", "2048",
                             "--metrics-every", "3600")
    script = tmp_path / "load.py"
    script.write_text(LOAD)
    info = str(run / "server.json")

    def start(*args: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, str(script), info, *args], cwd=REPO,
                                env=env(), stdout=subprocess.PIPE, text=True)

    def result(proc: subprocess.Popen) -> dict:
        out, _ = proc.communicate(timeout=120)
        assert proc.returncode == 0, out
        return json.loads(out.strip().splitlines()[-1])

    seconds, pairs = "3", 4
    try:
        assert result(start("table", "0", "1000"))["made"] == 1000
        # Alternated, and each run with pollers judged against the runs alone just before
        # and after it: the shared machine's load drifts by 2x within a minute, so only
        # neighbours compare; the median of the pairs' ratios is the figure.
        alone, polled, replies = [result(start("push", seconds))["per_s"]], [], 0
        for _ in range(pairs):
            pollers = start("poll", seconds, "8")
            polled.append(result(start("push", seconds))["per_s"])
            replies += result(pollers)["replies"]
            alone.append(result(start("push", seconds))["per_s"])
    finally:
        assert stop(server) == 0
    ratios = sorted(p / ((a + b) / 2) for p, a, b in zip(polled, alone, alone[1:]))
    ratio = statistics.median(ratios)
    print(f"\nFIGURE stats pollers: updates/s alone {', '.join(f'{x:.1f}' for x in alone)}, "
          f"with 8 pollers at full rate {', '.join(f'{x:.1f}' for x in polled)} (each against "
          f"its neighbours alone: {', '.join(f'{r:.2f}' for r in ratios)}; median {ratio:.2f}); "
          f"{replies} snapshots of a 1,000-worker table served in {pairs} x {seconds} s")
    assert replies >= 8 * pairs and ratio >= 0.8  # every poller answered in every run


# -- 3. keys with roles, worker ids bound to keys -----------------------------------------


def test_a_stats_key_only_reads_stats_and_a_worker_id_belongs_to_its_first_key(tmp_path):
    root = tmp_path / "keys"
    S.generate_keys(root, ("alice", "mallory"))
    from click.testing import CliRunner

    made = CliRunner().invoke(__import__("cli").main, ["keys", "generate", str(root),
                                                       "--client", "dashboard", "--role",
                                                       "stats"])
    assert made.exit_code == 0 and "role stats" in made.output, made.output
    assert S.key_role(root / "clients" / "dashboard.key") == "stats"
    assert S.key_role(root / "clients" / "alice.key") == "worker"
    alice, mallory, dashboard = (S.load_client_keys(root, n) for n in
                                 ("alice", "mallory", "dashboard"))
    with running(keys=S.load_server_keys(root)) as server:
        # The stats key is refused at the training socket's handshake: it cannot push.
        with ServerClient(server.endpoint, "a3c", "honest", timeout_s=0.5,
                          keys=dashboard) as intruder:
            with pytest.raises(Exception, match="refused this client's CURVE key"):
                intruder.register()
        with ServerClient(server.endpoint, "a3c", "honest", timeout_s=10, keys=alice) as a:
            w = a.register()
            assert a.push(w.version, make_grads(0), frames=10, episodes=[WIN]).accepted
            # Another worker key cannot write alice's records: not a push, not a report.
            with ServerClient(server.endpoint, "a3c", "honest", timeout_s=10,
                              keys=mallory) as m:
                stolen = m.push(w.version, make_grads(1), frames=10 ** 6,
                                episodes=[WIN] * 1000)
                assert (stolen.accepted, stolen.reason) == (False, "worker-id-taken")
                with pytest.raises(Exception, match="belongs to another client key"):
                    m.report([WIN] * 1000, frames=10 ** 6)
            # Under its own id it is an ordinary worker.
            with ServerClient(server.endpoint, "a3c", "mallory-0", timeout_s=10,
                              keys=mallory) as m:
                assert m.register().version >= 0
            assert a.push(1, make_grads(2)).accepted  # alice is unaffected
        with StatsClient(server.stats_endpoint, timeout_s=10, keys=dashboard) as st:
            snap = st.snapshot()
    assert snap["version"] == 2 and snap["frames"] == 10 and snap["episodes"] == 1
    assert snap["workers"]["honest"]["key"] == "alice"
    assert snap["workers"]["honest"]["accepted"] == 2
    assert snap["refused"]["worker-id-taken"] == 2
    assert snap["auth"]["refused_role"] >= 1 and snap["auth"]["roles"] == ["worker"]
    assert snap["auth"]["stats"]["roles"] == ["stats", "worker"]


def test_a_key_written_before_roles_is_a_worker_key(tmp_path):
    root = tmp_path / "keys"
    S.generate_keys(root, ("old",))
    path = root / "clients" / "old.key"
    path.write_text("".join(line + "\n" for line in path.read_text().splitlines()
                            if "role" not in line))
    assert S.key_role(path) == "worker"
    path.write_text(path.read_text().replace("metadata\n", 'metadata\n    role = "root"\n'))
    with pytest.raises(S.KeysError, match="role 'root'"):
        S.key_role(path)


def test_the_policy_lag_histogram_has_power_of_two_buckets_and_survives_a_checkpoint():
    from parameter_server.stats import LAG_BUCKETS, StatsBook, lag_bucket_label

    book = StatsBook()
    for lag in (0, 0, 1, 2, 3, 4, 7, 8, 1000, 1 << 40):
        book.record_push("a3c", "w", lag, True)
    hist = book.snapshot(0)["roles"]["a3c"]["lag_histogram"]
    assert hist == {"0": 2, "1": 1, "2-3": 2, "4-7": 2, "8-15": 1, "512-1023": 1,
                    lag_bucket_label(LAG_BUCKETS - 1): 1}
    assert lag_bucket_label(LAG_BUCKETS - 1) == ">=4194304"
    again = StatsBook()
    again.load_state(book.to_state())
    assert again.snapshot(0)["roles"]["a3c"]["lag_histogram"] == hist
