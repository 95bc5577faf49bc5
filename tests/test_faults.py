"""Faults with real processes on 127.0.0.1: a worker killed (SIGKILL) in the middle of a push,
and the server killed and restarted with ``--resume`` while a real worker trains against it.

A pyzmq client cannot be stopped halfway through a message (ZeroMQ sends a message whole from
its I/O thread, in well under a millisecond on loopback), so the mid-push worker speaks
ZeroMQ's wire protocol (ZMTP 3.0, NULL security) on a plain TCP socket: greeting, READY, the
PUSH's kind and header frames, half of its gradient frame, then SIGKILL to itself. The same
program run to the end is an ordinary, accepted push: the control that proves its frames are
right. Figures are printed (``pytest -s``) for docs/reliability.md.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from parameter_server.checkpoint import latest_checkpoint, list_checkpoints, load_checkpoint
from parameter_server.client import ServerClient, ServerTimeout, StatsClient
from tests.test_server_processes import REPO, env, free_port, start_server, stop

RAW_PUSHER = textwrap.dedent("""
    # A DEALER speaking ZMTP 3.0 by hand: argv host port info.json complete|half
    import json, os, signal, socket, struct, sys
    import numpy as np
    from parameter_server import protocol as P
    host, port, info_path, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
    info = json.load(open(info_path))
    grads = {n: np.full(s, 0.01, np.float32) for n, s in info["layout"]}
    frames = P.encode_push(1, "a3c", "raw-" + mode, 0, grads, frames=10,
                           epoch=info["epoch"], want_weights=False)
    frames = [bytes(f) if not isinstance(f, np.ndarray) else f.tobytes() for f in frames]
    s = socket.create_connection((host, port), timeout=10)
    greeting = (b"\\xff" + b"\\0" * 8 + b"\\x7f" + b"\\x03\\x00" + b"NULL".ljust(20, b"\\0")
                + b"\\0" + b"\\0" * 31)
    s.sendall(greeting)
    got = b""
    while len(got) < 64:
        got += s.recv(64 - len(got))
    assert got[0] == 0xff and got[10] == 3, got
    prop = b"\\x0bSocket-Type" + struct.pack(">I", 6) + b"DEALER"
    body = b"\\x05READY" + prop
    s.sendall(bytes([0x04, len(body)]) + body)

    def frame(data, more):
        flags = (0x01 if more else 0) | (0x02 if len(data) > 255 else 0)
        size = struct.pack(">Q", len(data)) if len(data) > 255 else bytes([len(data)])
        return bytes([flags]) + size + data

    wire = b"".join(frame(f, i < len(frames) - 1) for i, f in enumerate(frames))
    if mode == "half":
        cut = len(wire) - len(frames[-1]) // 2  # the header is whole, the gradient half
        s.sendall(wire[:cut])
        print("sent", cut, "of", len(wire), flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    s.sendall(wire)
    s.settimeout(20)
    reply = s.recv(1 << 16)  # the server's READY and then the PUSH_REPLY
    while b"accepted" not in reply:
        reply += s.recv(1 << 16)
    print("replied", flush=True)
""")


def test_a_worker_killed_mid_push_leaves_no_partial_update(tmp_path):
    run = tmp_path / "run"
    port = free_port()
    bind = f"tcp://127.0.0.1:{port}"
    server, info = start_server(run, bind, f"tcp://127.0.0.1:{free_port()}")
    script = tmp_path / "raw.py"
    script.write_text(RAW_PUSHER)
    info_path = run / "server.json"

    def raw(mode: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(script), "127.0.0.1", str(port),
                               str(info_path), mode], cwd=REPO, env=env(), timeout=90,
                              capture_output=True, text=True)
    try:
        with ServerClient(bind, "a3c", "honest", timeout_s=20) as honest, \
                StatsClient(info["stats_endpoint"], timeout_s=10) as stats:
            w = honest.register()
            # The control: the same raw program, run to the end, makes an accepted push.
            done = raw("complete")
            assert done.returncode == 0 and "replied" in done.stdout, done.stderr
            assert stats.snapshot()["version"] == 1
            # Killed halfway through the gradient frame: nothing of it is applied.
            killed = raw("half")
            assert killed.returncode == -signal.SIGKILL, killed.stderr
            assert "sent" in killed.stdout
            time.sleep(0.5)
            snap = stats.snapshot()
            assert snap["version"] == 1 and "raw-half" not in snap["workers"]
            assert snap["refused_total"] == 0  # not even a malformed message reached it
            for i in range(3):  # and the server serves on
                reply = honest.push(snap["version"] + i, {k: np.zeros_like(v) for k, v in
                                                          w.weights.items()})
                assert reply.accepted
            final = stats.snapshot()
        assert final["version"] == 4 and server.poll() is None
        print(f"\nFIGURE mid-push kill: {killed.stdout.strip()} bytes, version "
              f"{snap['version']} before and after, refused {snap['refused_total']}, server "
              f"then applied 3 more pushes (version {final['version']})")
    finally:
        assert stop(server) == 0


WORKER_ARGS = ["--t-max", "10", "--timeout", "2"]


def _stats_or_none(endpoint: str):
    try:
        with StatsClient(endpoint, timeout_s=1.0) as s:
            return s.snapshot()
    except ServerTimeout:
        return None


def _wait(predicate, timeout_s: float, what: str, proc: subprocess.Popen | None = None):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the worker exited ({proc.returncode}) before {what}: "
                                 f"{proc.stdout.read()}")
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.mark.slow  # two cold server starts and a worker: ~40 s on a busy 2-core machine
def test_a_killed_server_resumes_and_refuses_every_old_push_by_epoch(tmp_path):
    run = tmp_path / "run"
    port, stats_port = free_port(), free_port()
    bind, stats_bind = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{stats_port}"
    every = 2.0
    first, info1 = start_server(run, bind, stats_bind, "--checkpoint-every", str(every))
    worker = subprocess.Popen(
        [sys.executable, str(REPO / "cli.py"), "worker", "--server", bind, "--role", "a3c",
         "--id", "w", *WORKER_ARGS], cwd=REPO, env=env(), stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    second = None
    try:
        with ServerClient(bind, "a3c", "old", timeout_s=10) as old:
            welcome = old.register()
            _wait(lambda: (s := _stats_or_none(stats_bind)) and s["workers"].get("w", {}).get(
                "accepted", 0) >= 5 and s, 120, "the worker's first updates", worker)
            _wait(lambda: list_checkpoints(run / "checkpoints"), 30, "a checkpoint")
            time.sleep(every * 0.6)  # some updates past the last checkpoint
            before = _stats_or_none(stats_bind)
            stop(first, signal.SIGKILL)
            killed_at, killed_wall = time.monotonic(), time.time()
            v_kill = before["version"]
            last = load_checkpoint(latest_checkpoint(run / "checkpoints"))
            v_ckpt, ckpt_age = last.version, killed_wall - last.saved_at

            second, info2 = start_server(run, bind, stats_bind, "--resume", str(run),
                                         "--checkpoint-every", str(every))
            assert info2["version"] == v_ckpt and info2["epoch"] != info1["epoch"]
            # A push from before the kill on the version the new server has now: the version
            # number matches, the epoch does not; refused, not applied.
            stale = old.push(v_ckpt, {k: np.zeros_like(v) for k, v in welcome.weights.items()},
                             want_weights=False)
            assert (stale.accepted, stale.reason) == (False, "epoch")
            # The worker reconnects by itself and its pushes are applied again.
            back = _wait(lambda: (s := _stats_or_none(stats_bind)) and s["workers"].get(
                "w", {}).get("alive") and s["updates"] > v_ckpt + 2 and s, 90,
                "the worker's updates on the restarted server", worker)
            rejoined_s = time.monotonic() - killed_at
        refused_epoch = back["refused"].get("epoch", 0)
        assert refused_epoch >= 1
        lost = v_kill - v_ckpt
        rate = before["updates_per_s"]
        # What is lost is what came after the last checkpoint, and that checkpoint is at most
        # one interval old (plus the loaded machine's delay in writing it).
        assert lost >= 0 and ckpt_age <= every + 3.0, (lost, ckpt_age)
        print(f"\nFIGURE server kill -9: version {v_kill} at the kill (at least), resumed at "
              f"{v_ckpt} from the last checkpoint, written {ckpt_age:.1f} s before the kill: "
              f"{lost} updates lost with --checkpoint-every {every:.0f} s (rate then "
              f"{rate:.1f} updates/s over 10 s); {refused_epoch} pushes refused by epoch; "
              f"the worker pushed again {rejoined_s:.1f} s after the kill (server restart "
              f"included)")
    finally:
        worker.send_signal(signal.SIGTERM)
        try:
            out, _ = worker.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            worker.kill()
            out, _ = worker.communicate(timeout=10)
        stop(first, signal.SIGKILL)
        if second is not None:
            assert stop(second) == 0
    assert "reconnecting in" in out
