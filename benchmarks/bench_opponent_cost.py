"""What a rule-based opponent costs a training run (issue 19).

Run:  .venv/bin/python -u benchmarks/bench_opponent_cost.py [--rounds R] [--opponents ...]

Runs the issue's command, ``pi-a3c train --workers 2 --demonstrators 0 --duration 40s``, once
per opponent per round (``static``, ``rule-based`` (the compiled agent) and
``rule-based-py`` (the readable one) by default), the opponents taking turns round after
round so that a shared machine's load falls on all of them alike. For each run it prints
the total env frames/s over the window from the moment both workers have pushed to the
end of ``--window`` seconds (wall time, the server's frame count), and the run's frames
over its whole duration (start-up included, `RUN_DIR/stopped.json`). Then each opponent's
mean window rate as a ratio to ``static``'s (the issue's goal for ``rule-based``: >= 0.9).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench_workers import _read_stats  # noqa: E402
from common import machine_description  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
GOAL = 0.9


def one_run(opponent: str, duration_s: float, window_s: float, tmp: Path,
            tag: str) -> tuple[float, float]:
    """``(window frames/s, whole-run frames/s)`` of one ``pi-a3c train`` run."""
    run_dir = tmp / f"train-{opponent}-{tag}"
    cmd = [sys.executable, "-m", "cli", "train", "--workers", "2", "--demonstrators", "0",
           "--duration", f"{duration_s:g}s", "--opponent", opponent, "--run-dir",
           str(run_dir), "--progress-every", "3600", "--checkpoint-every", "3600"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + duration_s
        while True:
            snap = _read_stats(run_dir)
            if snap and sum(w["accepted"] > 0 for w in snap["workers"].values()) == 2:
                break
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"train did not start; see {run_dir / 'logs'}")
            time.sleep(0.2)
        t0, f0 = time.perf_counter(), snap["frames"]
        time.sleep(window_s)
        snap = _read_stats(run_dir)
        window = (snap["frames"] - f0) / (time.perf_counter() - t0)
        proc.wait(duration_s + 120)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(60)
    stopped = json.loads((run_dir / "stopped.json").read_text())
    return window, float(stopped.get("frames") or 0) / duration_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--duration", type=float, default=40.0, help="seconds per run")
    parser.add_argument("--window", type=float, default=20.0,
                        help="measured seconds, from both workers' first push")
    parser.add_argument("--opponents", default="static,rule-based,rule-based-py")
    args = parser.parse_args()
    opponents = args.opponents.split(",")
    print(f"machine: {machine_description()}")
    print(f"pi-a3c train --workers 2 --demonstrators 0 --duration {args.duration:g}s "
          f"--opponent X; window {args.window:g} s after both workers pushed; "
          f"{args.rounds} round(s)")
    rates: dict[str, list[float]] = {o: [] for o in opponents}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for opponent in opponents:
                window, whole = one_run(opponent, args.duration, args.window, Path(tmp),
                                        str(r))
                rates[opponent].append(window)
                print(f"  round {r + 1} {opponent:<14} {window:8.0f} frames/s in the window, "
                      f"{whole:8.0f} over the whole run")
    base = statistics.mean(rates["static"]) if "static" in rates else None
    for opponent in opponents:
        mean = statistics.mean(rates[opponent])
        line = f"  {opponent:<14} mean {mean:8.0f} frames/s"
        if base and opponent != "static":
            ratio = mean / base
            line += f"  x{ratio:.2f} of static"
            if opponent == "rule-based":
                line += f" (goal >= x{GOAL}: {'met' if ratio >= GOAL else 'missed'})"
        print(line)


if __name__ == "__main__":
    main()
