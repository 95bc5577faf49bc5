"""The parameter server as its own OS process (``pi-a3c server``) with real client processes.

Several pushing processes advance the version and move the weights exactly as Adam says; stats
are readable while they push; a server killed hard (SIGKILL) and restarted with ``--resume`` on
the same port is reached again by the same client with the same version and weights. Every wait
is bounded.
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
import torch

from parameter_server.checkpoint import latest_checkpoint, load_checkpoint
from parameter_server.client import ServerClient, ServerTimeout, StatsClient, reconnect_backoff

REPO = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 90.0  # a cold torch import on a busy shared machine takes seconds
EP = {"reward": 1.0, "length": 12, "result": "win", "suicide": False, "frames": 12}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def start_server(run_dir: Path, bind: str, stats_bind: str, *extra: str) -> tuple[
        subprocess.Popen, dict]:
    """Start ``pi-a3c server`` and wait (bounded) for its server.json."""
    info_path = run_dir / "server.json"
    info_path.unlink(missing_ok=True)
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "cli.py"), "server", "--bind", bind, "--stats-bind",
         stats_bind, "--run-dir", str(run_dir), "--quiet", "--metrics-every", "0.2", *extra],
        cwd=REPO, env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if info_path.exists():
            info = json.loads(info_path.read_text())
            if info["pid"] == proc.pid:
                return proc, info
        if proc.poll() is not None:
            raise AssertionError(f"server exited with {proc.returncode}: {proc.stderr.read()}")
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("server did not write server.json in time")


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)
        raise AssertionError("server ignored the signal") from None


PUSHER = textwrap.dedent("""
    import json, pathlib, sys, time
    import numpy as np
    from parameter_server.client import ServerClient
    endpoint, role, wid, pushes = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    start_timeout_s = 90.0
    ep = {"reward": 1.0, "length": 12, "result": "win", "suicide": False, "frames": 12}
    with ServerClient(endpoint, role, wid, timeout_s=start_timeout_s) as c:
        w = c.register({"pid": 0})
        c.timeout_s = 20.0
        go, deadline = pathlib.Path(sys.argv[5]), time.monotonic() + start_timeout_s
        while not go.exists():
            assert time.monotonic() < deadline, "no go signal"
            time.sleep(0.02)
        # Every process pushes the same gradient, so the final weights do not depend on the
        # order in which the server received the pushes.
        rng = np.random.default_rng(0)
        grads = {k: rng.standard_normal(v.shape).astype(np.float32)
                 for k, v in sorted(w.weights.items())}
        # The demonstrator asks for acknowledgements only and PULLs when it is behind.
        want = role != "demonstrator"
        version, accepted, pulled = w.version, 0, 0
        for _ in range(pushes):
            r = c.push(version, grads, frames=12, episodes=[ep], want_weights=want)
            accepted += r.accepted
            if r.weights is not None:
                version = r.version
            else:
                assert not want
                fresh = c.pull(version)
                if fresh is not None:
                    version, pulled = fresh.version, pulled + 1
            time.sleep(0.15)
    print(json.dumps({"accepted": accepted, "version": version, "pulled": pulled}))
""")


def test_pushes_from_several_processes_advance_the_version_as_adam_says(tmp_path):
    run = tmp_path / "run"
    bind, stats_bind = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    script = tmp_path / "pusher.py"
    script.write_text(PUSHER)
    roles = [("a3c", "a3c-0"), ("a3c", "a3c-1"), ("demonstrator", "demo-0")]
    pushes = 6
    # The pushers start with the server: their HELLO waits in ZeroMQ's queue until it binds
    # (their first wait is bounded by START_TIMEOUT_S), so the two cold starts overlap.
    pushers = [subprocess.Popen([sys.executable, str(script), bind, role, wid, str(pushes),
                                 str(tmp_path / "go")],
                                cwd=REPO, env=env(), stdout=subprocess.PIPE, text=True)
               for role, wid in roles]
    server = None
    try:
        server, info = start_server(run, bind, stats_bind)
        with ServerClient(info["endpoint"], "observer", "test", timeout_s=20) as c:
            initial = c.register()
        assert initial.version == 0
        (tmp_path / "go").touch()  # the pushers push only once the initial weights are known
        seen_versions = []
        deadline = time.monotonic() + 120
        with StatsClient(info["stats_endpoint"], timeout_s=10) as stats:
            while any(p.poll() is None for p in pushers):
                assert time.monotonic() < deadline, "pushers did not finish in time"
                seen_versions.append(stats.snapshot()["version"])
                time.sleep(0.05)
            final = stats.snapshot()
        outputs = [json.loads(p.communicate(timeout=30)[0]) for p in pushers]
        total = pushes * len(roles)
        assert all(o["accepted"] == pushes for o in outputs)
        assert outputs[2]["pulled"] == pushes  # behind after each of its own pushes
        assert final["version"] == total
        assert any(0 < v < total for v in seen_versions), "stats not readable while pushing"
        assert final["roles"]["a3c"]["workers"] == 2 and final["roles"]["a3c"]["pushes"] == 12
        assert final["roles"]["demonstrator"]["episodes"] == pushes
        assert final["frames"] == 12 * total

        # The weights moved exactly as torch's Adam (lr 1e-4, eps 1e-5, wd 1e-5) says.
        rng = np.random.default_rng(0)
        names = sorted(initial.weights)
        grads = {k: rng.standard_normal(initial.weights[k].shape).astype(np.float32)
                 for k in names}
        params = [torch.nn.Parameter(torch.tensor(initial.weights[k])) for k in names]
        opt = torch.optim.Adam(params, lr=1e-4, eps=1e-5, weight_decay=1e-5)
        for _ in range(total):
            for p, k in zip(params, names):
                p.grad = torch.tensor(grads[k])
            opt.step()
        with ServerClient(info["endpoint"], "observer", "test", timeout_s=20) as c:
            now = c.pull(0)
        for p, k in zip(params, names):
            np.testing.assert_allclose(now.weights[k], p.detach().numpy(), rtol=1e-5, atol=1e-6)
    finally:
        for p in pushers:
            if p.poll() is None:
                p.kill()
        if server is not None:
            assert stop(server) == 0
    # SIGTERM made the server write its final checkpoint and metrics.
    assert latest_checkpoint(run / "checkpoints").name == f"ckpt-{total:09d}.pt"
    assert "a3c/win_rate" in (run / "metrics.csv").read_text().splitlines()[0]


def call_until_answered(fn, deadline_s: float):
    """Retry ``fn`` with the workers' backoff while the server restarts (bounded)."""
    deadline = time.monotonic() + deadline_s
    attempt = 0
    while True:
        try:
            return fn()
        except ServerTimeout:
            assert time.monotonic() < deadline, "restarted server never answered"
            time.sleep(reconnect_backoff(attempt, base_s=0.1, max_s=1.0))
            attempt += 1


@pytest.mark.slow  # three cold server starts; test_server.py has a fast in-process variant
def test_a_killed_server_restarted_with_resume_is_reached_again(tmp_path):
    port, stats_port = free_port(), free_port()
    bind, stats_bind = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{stats_port}"
    first, _ = start_server(tmp_path / "a", bind, stats_bind, "--checkpoint-every", "0.2")
    second = None
    try:
        with ServerClient(bind, "a3c", "w0", timeout_s=1.0) as c:
            w = c.register()
            grads = {k: np.full(v.shape, 0.5, np.float32) for k, v in w.weights.items()}
            version = w.version
            for _ in range(3):
                reply = c.push(version, grads, frames=12, episodes=[EP])
                version = reply.version
            at_kill = reply.weights
            # Wait (bounded) for the periodic checkpoint of version 3, then kill hard.
            deadline = time.monotonic() + 30
            while (latest_checkpoint(tmp_path / "a" / "checkpoints") is None
                   or latest_checkpoint(tmp_path / "a" / "checkpoints").name
                   != "ckpt-000000003.pt"):
                assert time.monotonic() < deadline, "no periodic checkpoint"
                time.sleep(0.05)
            stop(first, signal.SIGKILL)
            with pytest.raises(ServerTimeout, match=f"127.0.0.1:{port}"):
                c.heartbeat()

            second, _ = start_server(tmp_path / "b", bind, stats_bind, "--resume",
                                     str(tmp_path / "a"))
            back = call_until_answered(lambda: c.pull(0), 60)
            assert back.version == 3
            for k, v in at_kill.items():
                np.testing.assert_array_equal(back.weights[k], v)
            assert c.push(3, grads).version == 4
            snap = StatsClient(stats_bind, timeout_s=10).snapshot()
            # Counters came back with the checkpoint: 3 episodes before the kill.
            assert snap["roles"]["a3c"]["episodes"] == 3 and snap["updates"] == 4
    finally:
        stop(first, signal.SIGKILL)
        if second is not None:
            assert stop(second) == 0


@pytest.mark.slow  # two cold server starts
def test_a_killed_standalone_server_resumed_goes_on_from_its_runs_training_time(tmp_path):
    # As systemd restarts it: no supervisor hands the time over; the run's last metrics row
    # (every 0.2 s) holds the time the dead server had trained past its checkpoint.
    bind, stats_bind = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    run = tmp_path / "run"
    first, _ = start_server(run, bind, stats_bind, "--checkpoint-every", "4")
    second = None
    try:
        deadline = time.monotonic() + 30
        while latest_checkpoint(run / "checkpoints") is None:
            assert time.monotonic() < deadline, "no periodic checkpoint"
            time.sleep(0.05)
        time.sleep(1.5)  # trained on past the checkpoint (the next one is 4 s after it)
        with StatsClient(stats_bind, timeout_s=10) as stats:
            dead_at = stats.snapshot()["total_uptime_s"]
        stop(first, signal.SIGKILL)
        checkpointed_s = load_checkpoint(run).counters["uptime_s"]
        assert checkpointed_s < dead_at - 1.0
        second, _ = start_server(run, bind, stats_bind, "--resume", str(run))
        with StatsClient(stats_bind, timeout_s=20) as stats:
            resumed_at = stats.snapshot()["total_uptime_s"]
        assert dead_at - 0.5 <= resumed_at < dead_at + START_TIMEOUT_S
    finally:
        stop(first, signal.SIGKILL)
        if second is not None:
            assert stop(second) == 0
