"""``pi-a3c train``'s supervisor with real processes: a dead worker is restarted after a
backoff, and a run whose workers have all used their restarts stops with a clear message and
a non-zero exit instead of running on with no worker until its duration ends."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.test_train_e2e import ROOT, _stats, _wait_for


def test_train_stops_non_zero_when_no_worker_is_left(tmp_path):
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "train", "--run-dir", str(run_dir), "--workers", "1",
         "--demonstrators", "0", "--max-restarts", "1", "--t-max", "5", "--duration", "90s",
         "--progress-every", "60"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        pid = _wait_for(lambda: (s := _stats(run_dir)) and "a3c-0" in s["workers"]
                        and s["workers"]["a3c-0"]["meta"].get("pid"), 60, "the worker", proc)
        os.kill(pid, signal.SIGKILL)
        killed_at = time.monotonic()
        again = _wait_for(lambda: (s := _stats(run_dir)) and (p := s["workers"]["a3c-0"][
            "meta"].get("pid")) != pid and p, 40, "the restarted worker", proc)
        assert time.monotonic() - killed_at >= 0.25  # the first restart waits 0.25-0.5 s
        os.kill(again, signal.SIGKILL)
        out, _ = proc.communicate(timeout=60)  # used to run on, workerless, for 90 s
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 1, out
    assert re.search(r"a3c-0 exited \(code -9, killed by SIGKILL\); restart 1/1 in 0\.\d s", out), out
    assert "no worker left: all 1 exited and used their 1 restarts" in out
    assert "Traceback" not in out
    # The server was still stopped in order: its final checkpoint and a stopped server.json.
    assert list((run_dir / "checkpoints").glob("ckpt-*.pt"))
    assert '"stopped_at": null' not in (run_dir / "server.json").read_text()
