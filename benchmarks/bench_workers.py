"""Worker and training throughput (issue 4).

Run:  .venv/bin/python benchmarks/bench_workers.py [--seconds S] [--train-seconds S]
      [--workers 1,2,4] [--skip-train]

Prints:
  (a) A3C worker env frames/s on one core, the whole update loop without the network
      transport: act (forward per step), the game (opponent, step, observation, features),
      then per t_max segment the batched forward, backward and gradient export. Next to it,
      in the same run, the baseline of the game alone (the same loop choosing actions at
      random, no network), and the ratio, plus where a frame's time goes.
  (b) total env frames/s of ``pi-a3c train`` (server + N A3C workers as processes, no
      demonstrators) for each N, measured from the server's stats over a window after every
      worker has pushed, and each N's ratio to the first.
Figures are best-of-repeats in this process's CPU time, pinned to one core, for (a); wall
time for (b) (it is a multi-process figure). Nothing is rounded up or hard-coded.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from common import CPU_CLOCK, machine_description, pin_to_one_core  # noqa: E402
from workers.config import TrainConfig  # noqa: E402
from workers.model import build_model  # noqa: E402
from workers.rollout import Match, collect, network_chooser  # noqa: E402
from workers.update import compute_gradients  # noqa: E402


def _frames_per_s(loop, seconds: float, repeat: int) -> float:
    """Best (highest) frames per CPU second over ``repeat`` runs of ``seconds`` each."""
    best = 0.0
    for _ in range(repeat):
        frames, t0 = 0, CPU_CLOCK()
        while CPU_CLOCK() - t0 < seconds:
            frames += loop()
        best = max(best, frames / (CPU_CLOCK() - t0))
    return best


def bench_worker(seconds: float, repeat: int) -> None:
    torch.set_num_threads(1)
    pinned = pin_to_one_core()
    cfg = TrainConfig()
    model = build_model(8, seed=0)
    rng = np.random.default_rng(0)
    choose = network_chooser(model, rng)

    def random_choose(features, state, agent_id):
        return int(rng.integers(6))

    game_match = Match(cfg.game, cfg.opponent, seed=1)
    act_match = Match(cfg.game, cfg.opponent, seed=1)
    full_match = Match(cfg.game, cfg.opponent, seed=1)

    def game_only() -> int:
        return len(collect(game_match, random_choose, cfg.t_max))

    def acting() -> int:
        return len(collect(act_match, choose, cfg.t_max))

    def full() -> int:
        seg = collect(full_match, choose, cfg.t_max)
        compute_gradients(model, seg, cfg, "a3c", 800.0)
        return len(seg)

    base = _frames_per_s(game_only, seconds, repeat)
    act = _frames_per_s(acting, seconds, repeat)
    whole = _frames_per_s(full, seconds, repeat)
    us = lambda fps: 1e6 / fps  # noqa: E731
    print(f"(a) A3C worker, {cfg.game} vs {cfg.opponent}, t_max {cfg.t_max}, one torch thread, "
          f"{'pinned to one core' if pinned else 'NOT pinned'}, CPU time, best of {repeat} x "
          f"{seconds:g} s")
    print(f"    game alone (random actions, baseline)      {base:9.0f} frames/s "
          f"({us(base):6.0f} us/frame)")
    print(f"    + acting forward per step                  {act:9.0f} frames/s "
          f"({us(act):6.0f} us/frame, ratio {act / base:.3f} of baseline)")
    print(f"    + segment forward, backward, grad export   {whole:9.0f} frames/s "
          f"({us(whole):6.0f} us/frame, ratio {whole / base:.3f} of baseline)")
    print(f"    per frame: game {us(base):.0f} us, acting {us(act) - us(base):.0f} us, "
          f"learning {us(whole) - us(act):.0f} us")


def _read_stats(run_dir: Path):
    from parameter_server.client import ServerTimeout, read_stats

    info = run_dir / "server.json"
    if not info.exists():
        return None
    try:
        return read_stats(json.loads(info.read_text())["stats_endpoint"], timeout_s=5.0)
    except (ServerTimeout, ValueError, KeyError):
        return None


def train_frames_per_s(workers: int, window_s: float, tmp: Path) -> tuple[float, float]:
    """``(frames/s, updates/s)`` of ``pi-a3c train --workers N --demonstrators 0`` over a
    window that starts once every worker has pushed."""
    run_dir = tmp / f"train-{workers}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "train", "--workers", str(workers), "--demonstrators",
         "0", "--duration", f"{window_s + 120:g}s", "--run-dir", str(run_dir),
         "--progress-every", "3600", "--checkpoint-every", "3600"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while True:
            snap = _read_stats(run_dir)
            if snap and sum(w["accepted"] > 0 for w in snap["workers"].values()) == workers:
                break
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"train with {workers} workers did not start; see "
                                   f"{run_dir / 'logs'}")
            time.sleep(0.2)
        t0, f0, u0 = time.perf_counter(), snap["frames"], snap["updates"]
        time.sleep(window_s)
        snap = _read_stats(run_dir)
        dt = time.perf_counter() - t0
        return (snap["frames"] - f0) / dt, (snap["updates"] - u0) / dt
    finally:
        proc.terminate()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def bench_train(counts: list[int], window_s: float) -> None:
    print(f"(b) pi-a3c train, mini vs static, no demonstrators, wall time over a {window_s:g} s "
          f"window after all workers pushed")
    with tempfile.TemporaryDirectory() as tmp:
        base = None
        for n in counts:
            fps, ups = train_frames_per_s(n, window_s, Path(tmp))
            base = base or fps
            print(f"    {n} workers: {fps:8.0f} frames/s, {ups:7.1f} updates/s "
                  f"(ratio {fps / base:.2f} of {counts[0]} worker{'s' if counts[0] > 1 else ''})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0,
                        help="CPU seconds per repetition of each worker loop")
    parser.add_argument("--repeat", type=int, default=3, help="repetitions (best is kept)")
    parser.add_argument("--train-seconds", type=float, default=20.0,
                        help="measurement window per train run")
    parser.add_argument("--workers", default="1,2,4", help="worker counts for (b)")
    parser.add_argument("--skip-train", action="store_true", help="only (a)")
    args = parser.parse_args()
    print(f"machine: {machine_description()}")
    if not args.skip_train:
        # (b) first: (a) pins this process to one core, which its children would inherit.
        bench_train([int(n) for n in args.workers.split(",")], args.train_seconds)
    bench_worker(args.seconds, args.repeat)


if __name__ == "__main__":
    main()
