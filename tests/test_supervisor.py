"""``pi-a3c train``'s supervisor with real processes: a dead worker is restarted after a
backoff, and a run whose workers have all used their restarts stops with a clear message and
a non-zero exit instead of running on with no worker until its duration ends; a killed server
is brought back from its newest checkpoint and the worker trains on against it."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_train_e2e import ROOT, _stats, _wait_for


def test_server_readings_keep_the_last_good_reading_and_count_what_deaths_lost():
    from workers.launch.supervisor import ServerReadings

    r = ServerReadings()
    assert r.resumed(7) == (0, 7) and r.updates_lost == 0  # no reading yet: none counted
    r.read({"version": 40, "total_uptime_s": 12.5})
    at = r.uptime_at
    assert r.version == 40 and at[0] == 12.5 and at[1] <= time.monotonic()
    for bad in ({"version": True, "total_uptime_s": float("nan")},
                {"version": "41", "total_uptime_s": -1.0}, {"total_uptime_s": True}, {}):
        r.read(bad)
        assert r.version == 40 and r.uptime_at == at, bad
    assert r.resumed(30) == (10, 40) and r.updates_lost == 10 and r.version == 30
    r.read({"version": 35})
    assert r.resumed(36) == (0, 35) and r.updates_lost == 10  # ahead of the last look


def test_server_restarts_are_counted_backed_off_and_capped_for_both_launchers():
    from workers.launch.supervisor import RESTART_BACKOFF_S, ServerReadings

    r = ServerReadings()
    r.read({"version": 50})
    delays = []
    for n in (1, 2):
        delay, line = r.next_restart("exited (code 1)", 2, "see logs/server.log")
        delays.append(delay)
        assert line == (f"the parameter server exited (code 1); restart {n}/2 from its "
                        f"newest checkpoint in {delay:.1f} s")
    base = RESTART_BACKOFF_S[0]
    assert base / 2 <= delays[0] <= base and base <= delays[1] <= 2 * base  # jittered, doubling
    with pytest.raises(RuntimeError, match=r"exited \(code 1\), and it has used its 2 "
                                           r"restarts: see logs/server.log"):
        r.next_restart("exited (code 1)", 2, "see logs/server.log")
    assert r.restarts == 2
    assert r.back({"version": 44, "epoch": 9}) == (
        "the parameter server is back at version 44 (epoch 9): at least 6 updates lost "
        "(version 50 was the last seen); the workers reconnect by themselves")
    assert r.updates_lost == 6 and r.version == 44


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
    # The kernels were compiled (or loaded) before the clock started (`workers.launch.warm`).
    assert "warm-up: kernels ready in" in (run_dir / "logs" / "warm-up.log").read_text()


@pytest.mark.slow  # a train run, a killed server and its restart: ~40 s on 2 busy cores
def test_train_brings_a_killed_server_back_from_its_newest_checkpoint(tmp_path):
    # kill -9 of the server used to stop the whole run 12 s later; now the supervisor starts
    # a new server on the same endpoints from the newest checkpoint (a new epoch), and the
    # worker, which keeps its endpoint, reconnects by itself and trains on.
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "train", "--run-dir", str(run_dir), "--workers", "1",
         "--demonstrators", "0", "--t-max", "5", "--duration", "150s", "--progress-every",
         "60", "--checkpoint-every", "10", "--timeout", "2"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        first = _wait_for(lambda: (s := _stats(run_dir)) and s["workers"].get("a3c-0", {}).get(
            "accepted", 0) >= 3 and (run_dir / "checkpoints").is_dir() and any(
            (run_dir / "checkpoints").glob("ckpt-*.pt")) and s, 90, "updates and a checkpoint",
            proc)
        info = json.loads((run_dir / "server.json").read_text())
        # Seconds of training after the checkpoint, which the crash loses (the supervisor
        # looks at the version and the training time once a second).
        time.sleep(6.0)
        at_kill = _stats(run_dir)
        os.kill(info["pid"], signal.SIGKILL)
        killed_at = time.monotonic()
        back = _wait_for(lambda: (i := json.loads((run_dir / "server.json").read_text())
                                  if (run_dir / "server.json").exists() else None)
                         and i["pid"] != info["pid"] and (s := _stats(run_dir))
                         and s["epoch"] != first["epoch"]
                         and s["workers"].get("a3c-0", {}).get("accepted", 0) >= 1
                         and s["updates"] > i["version"] and s, 90,
                         "the worker's updates on the restarted server", proc)
        back_s = time.monotonic() - killed_at
        # The restarted server's training time goes on from the dead one's, the restart
        # included, rather than stepping back to its checkpoint's (about 6 s earlier).
        # (at_kill is read just before the kill, back just before back_s is taken: the
        # two clocks can differ by the time the stats reads take, a fraction of a second.)
        gap = back["total_uptime_s"] - at_kill["total_uptime_s"]
        assert back_s - 1.0 <= gap <= back_s + 1.0, (at_kill["total_uptime_s"],
                                                     back["total_uptime_s"], back_s)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, out
    assert re.search(r"the parameter server exited \(code -9, killed by SIGKILL\); restart 1/5 "
                     r"from its newest checkpoint in 0\.\d s", out), out
    found = re.search(r"back at version (\d+) \(epoch \d+\): at least (\d+) updates lost", out)
    assert found, out
    stopped = json.loads((run_dir / "stopped.json").read_text())
    assert stopped["server_restarts"] == 1 and stopped["updates_lost"] == int(found.group(2))
    assert "Traceback" not in out
    print(f"\nFIGURE server kill -9 under train: back and training {back_s:.1f} s after the "
          f"kill, resumed at version {found.group(1)}, at least {found.group(2)} updates lost")
