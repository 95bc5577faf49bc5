"""``train --launcher ray`` on a local Ray cluster started by the test (``ray.init()`` on this
machine, with a custom resource standing for the demonstrator nodes' label). Skipped when Ray
is not installed (``pip install 'pi-a3c[ray]'``); CI installs the extra. Slow: Ray's start and
an actor per process, each importing torch."""
from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest

from parameter_server.checkpoint import load_checkpoint
from parameter_server.client import ServerTimeout, read_stats
from workers.config import TrainConfig

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.slow


def test_train_places_server_and_workers_as_ray_actors_and_restarts_a_dead_one(tmp_path):
    from workers.launch.ray_launcher import train_on_ray

    ray.init(num_cpus=4, resources={"planner": 2}, include_dashboard=False,
             log_to_driver=False)
    try:
        run_dir = tmp_path / "run"
        cfg = TrainConfig(workers=1, demonstrators=1, t_max=10, rollouts=8, depth=4,
                          duration_s=150.0, run_dir=str(run_dir), progress_every_s=2.0,
                          checkpoint_every_s=600.0, timeout_s=5.0)
        lines: list[str] = []
        result: dict = {}
        done = threading.Event()
        thread = threading.Thread(target=lambda: result.update(summary=train_on_ray(
            cfg, demonstrator_resource="planner", echo=lines.append, should_stop=done.is_set)))
        thread.start()

        def stats():
            try:
                info = json.loads((run_dir / "server.json").read_text())
                return read_stats(info["stats_endpoint"], timeout_s=2.0)
            except (OSError, ValueError, KeyError, ServerTimeout):
                return None

        def wait(pred, timeout_s, what):
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                assert thread.is_alive(), f"train_on_ray ended early: {lines}"
                snap = stats()
                if snap is not None and pred(snap):
                    return snap
                time.sleep(0.5)
            raise AssertionError(f"timed out waiting for {what}: {lines}")

        try:
            first = wait(lambda s: all(s["roles"].get(r, {}).get("accepted", 0) > 0
                                       for r in ("a3c", "demonstrator")), 240,
                         "updates from both roles")
            # Kill the A3C worker's actor process: the launcher starts it again.
            pid = first["workers"]["a3c-0"]["meta"]["pid"]
            os.kill(pid, signal.SIGKILL)
            wait(lambda s: s["workers"]["a3c-0"]["meta"].get("pid") not in (None, pid)
                 and s["workers"]["a3c-0"]["accepted"] > first["workers"]["a3c-0"]["accepted"],
                 120, "the restarted worker's updates")
        finally:
            done.set()
            thread.join(timeout=240)
        assert not thread.is_alive(), lines
        summary = result["summary"]
        assert summary.restarts["a3c-0"] == 1, (summary.restarts, lines)
        final = summary.final_stats
        placements = final["ray"]["placements"]
        assert "planner" in placements["demo-0"]["resources"]
        assert "planner" not in placements["a3c-0"]["resources"]
        assert placements["a3c-0"]["pid"] != pid
        ckpt = load_checkpoint(run_dir)  # the final checkpoint, in the driver's run directory
        assert ckpt.version == final["version"] > first["version"]
        assert any("restart 1/" in line for line in lines), lines
        assert any(line.startswith("[") and "upd/s" in line for line in lines), lines
    finally:
        ray.shutdown()
