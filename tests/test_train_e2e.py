"""End to end, as a user runs it: ``pi-a3c train`` starts a server and two workers of each role
as separate processes on random loopback ports; the stats are read while it trains, a killed
worker is restarted, the version advances, and the last checkpoint resumes with the same
version and weights. Every wait is bounded."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from parameter_server.checkpoint import load_weights, resolve_checkpoint
from parameter_server.client import ServerTimeout, read_stats
from parameter_server.server import ParameterServer

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--rollouts", "8", "--depth", "5", "--t-max", "10", "--progress-every", "2",
        "--checkpoint-every", "600"]


def _train(run_dir: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "cli", "train", "--run-dir", str(run_dir), *TINY, *args],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_for(condition, timeout_s: float, what: str, proc: subprocess.Popen):
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if proc.poll() is not None:
            raise AssertionError(f"train exited ({proc.returncode}) before {what}:\n"
                                 f"{proc.stdout.read()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.2)


def _stats(run_dir: Path):
    info = run_dir / "server.json"
    if not info.exists():
        return None
    try:
        return read_stats(json.loads(info.read_text())["stats_endpoint"], timeout_s=2.0)
    except (ServerTimeout, ValueError, KeyError):
        return None


def _accepted(snap, role: str) -> int:
    return (snap or {}).get("roles", {}).get(role, {}).get("accepted", 0)


def test_train_end_to_end_then_resume(tmp_path):
    run_dir = tmp_path / "run"
    proc = _train(run_dir, "--workers", "2", "--demonstrators", "2", "--duration", "120s")
    try:
        # Stats are readable while training, and both roles' gradients are applied.
        first = _wait_for(lambda: (s := _stats(run_dir)) and _accepted(s, "a3c") > 0
                          and _accepted(s, "demonstrator") > 0 and s, 50,
                          "updates from both roles", proc)
        assert set(first["workers"]) >= {"a3c-0", "a3c-1", "demo-0", "demo-1"}
        # Kill one worker outright: the supervisor restarts it (a new pid registers).
        pid = first["workers"]["a3c-0"]["meta"]["pid"]
        os.kill(pid, signal.SIGKILL)
        later = _wait_for(lambda: (s := _stats(run_dir)) and
                          s["workers"]["a3c-0"]["meta"].get("pid") != pid and s, 40,
                          "the restarted worker", proc)
        assert later["version"] > first["version"]
        # Ctrl-C: the supervisor stops the workers, then the server (final checkpoint).
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, out
    assert "a3c-0 exited" in out and "restart 1/" in out and "interrupted" in out
    assert "win" in out and "suicide" in out  # progress lines
    for name in ("config.json", "metrics.csv", "server.json"):
        assert (run_dir / name).is_file(), name
    assert json.loads((run_dir / "config.json").read_text())["demonstrators"] == 2

    # The final checkpoint resumes with the same version and weights: a server resumed from
    # the run directory (in this process, to spare a second cold start) serves exactly what
    # was saved, and its own final checkpoint holds it again.
    version, weights = load_weights(resolve_checkpoint(run_dir))
    assert version >= later["version"]
    resumed_dir = tmp_path / "resumed"
    server = ParameterServer(weights, "tcp://127.0.0.1:*", None, resumed_dir,
                             resume=run_dir, tensorboard=False)
    assert server.run(duration_s=0.2)["version"] == version
    again_version, again = load_weights(resolve_checkpoint(resumed_dir))
    assert again_version == version and again.keys() == weights.keys()
    assert all(np.array_equal(again[k], weights[k]) for k in weights)

    # A curriculum's next stage starts from this run's weights at version 0; one whose
    # network does not fit them (a 29th input plane) is refused with the reason, not hung.
    second = tmp_path / "second"
    proc = _train(second, "--workers", "1", "--demonstrators", "0", "--duration", "3s",
                  "--init-from", str(run_dir))
    out, _ = proc.communicate(timeout=90)
    assert proc.returncode == 0, out
    options = json.loads((second / "server.json").read_text())["options"]
    assert options["init_version"] == version and str(run_dir) in options["init_from"]
    assert load_weights(resolve_checkpoint(second))[0] < version  # its own count, from 0
    misfit = _train(tmp_path / "misfit", "--workers", "1", "--demonstrators", "0",
                    "--duration", "3s", "--recent-cells", "--init-from", str(run_dir))
    out, _ = misfit.communicate(timeout=90)
    assert misfit.returncode != 0 and "does not fit this run's network" in out, out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped) counts as gone.
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.slow
def test_a_killed_supervisor_leaves_no_orphans(tmp_path):
    run_dir = tmp_path / "run"
    proc = _train(run_dir, "--workers", "1", "--demonstrators", "1", "--duration", "120s",
                  "--timeout", "3")
    try:
        snap = _wait_for(lambda: (s := _stats(run_dir)) and len(s["workers"]) == 2 and s, 60,
                         "both workers", proc)
        pids = [w["meta"]["pid"] for w in snap["workers"].values()]
        pids.append(json.loads((run_dir / "server.json").read_text())["pid"])
    finally:
        proc.kill()
        proc.wait(10)
    deadline = time.monotonic() + 30
    while any(_alive(p) for p in pids):
        assert time.monotonic() < deadline, f"orphans still running: {pids}"
        time.sleep(0.2)
