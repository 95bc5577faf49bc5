"""A soak (a benchmark: 10 minutes by default, ``SOAK_S`` seconds): ``pi-a3c train`` with 4
A3C workers and 4 demonstrators planning through a ``pi-a3c planner`` service, the stats
polled every second. The server's and the planner service's resident memory stay flat (start, peak and end
are printed for docs/reliability.md: start is taken after a warm-up, so that imports and first
allocations are not counted as growth), and nothing is refused.

    SOAK_S=600 .venv/bin/python -m pytest -m benchmark tests/test_soak.py -s
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from parameter_server.client import ServerTimeout, StatsClient
from planner_service.client import PlannerClient
from tests.test_server_processes import REPO, env, free_port

pytestmark = pytest.mark.benchmark  # 10 minutes: run on purpose, not in CI
SOAK_S = float(os.environ.get("SOAK_S", "600"))
WARM_UP_S = min(60.0, SOAK_S / 5)
# Growth allowed between the warm-up sample and the end (allocator noise, a few caches).
FLAT_MB = 64.0


def rss_mb(pid: int) -> float:
    """Resident memory of ``pid`` and its children (the planner pool is several processes)."""
    total = 0
    pids = [pid]
    while pids:
        p = pids.pop()
        try:
            status = Path(f"/proc/{p}/status").read_text()
        except OSError:
            continue
        total += next(int(line.split()[1]) for line in status.splitlines()
                      if line.startswith("VmRSS:"))
        # Children are listed per thread (the broker thread starts the planners).
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                pids.extend(int(c) for c in (task / "children").read_text().split())
            except OSError:
                pass
    return total / 1024.0


def test_soak_eight_workers_and_a_planner_service(tmp_path):
    planner_ep = f"tcp://127.0.0.1:{free_port()}"
    planner = subprocess.Popen([sys.executable, str(REPO / "cli.py"), "planner", "--bind",
                                planner_ep, "--procs", "1", "--rollouts", "16"], cwd=REPO,
                               env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run_dir = tmp_path / "run"
    train = subprocess.Popen(
        [sys.executable, str(REPO / "cli.py"), "train", "--run-dir", str(run_dir), "--workers",
         "4", "--demonstrators", "4", "--planner", planner_ep, "--rollouts", "16", "--depth",
         "6", "--duration", f"{SOAK_S + WARM_UP_S + 30:.0f}s", "--checkpoint-every", "60",
         "--progress-every", "30"], cwd=REPO, env=env(), stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    samples: dict[str, list[float]] = {"server": [], "planner": []}
    polls = failures = 0
    try:
        deadline = time.monotonic() + 180
        while not (run_dir / "server.json").exists():
            assert time.monotonic() < deadline and train.poll() is None, "train did not start"
            time.sleep(0.5)
        info = json.loads((run_dir / "server.json").read_text())
        server_pid = info["pid"]
        with StatsClient(info["stats_endpoint"], timeout_s=5) as stats:
            t0 = time.monotonic()
            start = {}
            while time.monotonic() - t0 < WARM_UP_S + SOAK_S:
                assert train.poll() is None, train.stdout.read()
                try:
                    snap = stats.snapshot()
                    polls += 1
                except ServerTimeout:
                    failures += 1
                    snap = None
                if time.monotonic() - t0 >= WARM_UP_S:
                    if not start:
                        start = {"server": rss_mb(server_pid), "planner": rss_mb(planner.pid),
                                 "version": snap["version"] if snap else None}
                    samples["server"].append(rss_mb(server_pid))
                    samples["planner"].append(rss_mb(planner.pid))
                time.sleep(1.0)
            final = stats.snapshot()
        with PlannerClient(planner_ep, timeout_s=10) as pc:
            pcounters = pc.stats()["counters"]
    finally:
        train.send_signal(signal.SIGINT)
        try:
            out, _ = train.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            train.kill()
            out, _ = train.communicate(timeout=30)
        planner.send_signal(signal.SIGINT)
        try:
            planner.wait(timeout=30)
        except subprocess.TimeoutExpired:
            planner.kill()
    report = {name: (s[0], max(s), s[-1]) for name, s in samples.items()}
    print(f"\nFIGURE soak {SOAK_S:.0f} s after a {WARM_UP_S:.0f} s warm-up: RSS MB (start, "
          f"peak, end) server {tuple(round(x, 1) for x in report['server'])}, planner service "
          f"(broker + planner) {tuple(round(x, 1) for x in report['planner'])}; version "
          f"{start['version']} -> {final['version']}, frames {final['frames']}, refused "
          f"{final['refused']}; stats polls {polls} answered, {failures} timed out; planner "
          f"counters served {pcounters['served']} refused {pcounters['refused']} deadline "
          f"{pcounters['deadline_errors']} deaths {pcounters['planner_deaths']}")
    assert failures == 0 and final["refused"] == {}
    assert pcounters["refused"] == 0 and pcounters["planner_deaths"] == 0
    for name, (first, peak, last) in report.items():
        assert last - first < FLAT_MB and peak - first < FLAT_MB, (name, report)
    assert final["roles"]["a3c"]["workers"] == 4 and final["roles"]["demonstrator"][
        "workers"] == 4
