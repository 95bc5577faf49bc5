"""``pi-a3c worker`` as a separate OS process against a server elsewhere (here: a thread of the
test process), as on another host: several workers push, SIGTERM stops them all."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from parameter_server.client import read_stats
from tests.test_worker_server import ServerThread

ROOT = Path(__file__).resolve().parents[1]


# Slow (two more torch processes); the default end-to-end test covers the same worker code
# started by `pi-a3c train`.
@pytest.mark.slow
def test_worker_command_with_count_pushes_and_stops_on_sigterm(tmp_path):
    srv = ServerThread("tcp://127.0.0.1:*", tmp_path, stats_bind="tcp://127.0.0.1:*")
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "worker", "--server", srv.endpoint, "--role", "a3c",
         "--count", "2", "--id", "remote", "--t-max", "5", "--timeout", "5"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        while not {"remote-0", "remote-1"} <= _pushers(srv):
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "no pushes from both workers within 60 s"
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=40)
        assert proc.returncode == 0, out
        assert "2 a3c workers" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        srv.stop()
    assert srv.server.version >= 2


def _pushers(srv: ServerThread) -> set[str]:
    snap = read_stats(srv.server.stats_endpoint, timeout_s=5.0)
    return {wid for wid, w in snap["workers"].items() if w["accepted"] > 0}


@pytest.mark.slow
def test_demonstrator_through_a_planner_service_and_without_it(tmp_path):
    from planner_service.mcts import MCTSConfig
    from planner_service.service import PlannerService
    from workers.config import TrainConfig
    from workers.worker import Worker

    srv = ServerThread("tcp://127.0.0.1:*", tmp_path)
    svc = PlannerService("tcp://127.0.0.1:*", procs=1, defaults=MCTSConfig(rollouts=4))
    thread, stop = svc.start_thread()
    try:
        cfg = TrainConfig(t_max=5, rollouts=4, depth=3, planner=svc.endpoint, timeout_s=30.0)
        with Worker(cfg, "demonstrator", "demo-svc", srv.endpoint, seed=0) as worker:
            assert worker.run(max_updates=2, give_up_after_s=30).updates == 2
        # The service goes away: moves are planned in-process and training goes on.
        stop.set()
        thread.join(timeout=15)
        with Worker(cfg.replace(timeout_s=1.0), "demonstrator", "demo-fb", srv.endpoint,
                    seed=1) as fallback:
            assert fallback.run(max_updates=1, give_up_after_s=30).updates == 1
    finally:
        stop.set()
        srv.stop()
