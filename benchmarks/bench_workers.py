"""Worker and training throughput (issues 4 and 9).

Run:  .venv/bin/python -u benchmarks/bench_workers.py [--ns 1,2,4,8,16,32] [--seconds S]
      [--repeat R] [--train-seconds S] [--train-ns 1,16] [--skip-train] [--skip-memory]
      [--skip-worker] [--precisions fp32,bf16]

Prints:
  (a) one A3C worker's whole update loop on one core, without the transport (the games,
      the acting forwards, then per update the batched forward, backward, clipping and the
      flat gradient), env frames/s for each N = envs_per_worker, next to, in the same run:
        - the game alone: the same collector over N = 16 kernel-stepped games with random
          actions and no network (observation planes included);
        - the bare network cost: a forward at batch 1 per frame plus a forward/backward at
          batch 21 (20 frames and the bootstrap state) per 20 frames, on the plain network;
        - the previous single-game worker (`Match` + `collect` + `network_chooser` from
          `single_game.py`, and the gradient of one segment; the Python game), the figure
          the N rows are compared to.
      Each N is timed once per precision of --precisions (the workers' `precision`:
      fp32, and bf16 mixed precision where the CPU has bfloat16 matrix units).
      Variants are timed in turn, round after round, and each figure is the median of the
      rounds (CPU time of this process, pinned to one core).
  (m) memory: the peak resident set of a fresh process that builds one worker for each N
      and runs 5 updates, next to one that imports the same modules and builds nothing.
  (b) ``pi-a3c train --workers 2 --demonstrators 0`` total env frames/s, and
      ``--workers 1 --demonstrators 1`` each role's frames/s, for each N of --train-ns,
      wall time over a window that starts once every worker has pushed, for each precision.
Nothing is rounded up or hard-coded.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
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
from workers.model import FlatGradients, build_model, native_bf16  # noqa: E402
from single_game import collect, network_chooser  # noqa: E402
from workers.rollout import BatchCollector, KernelMatch, Match  # noqa: E402
from workers.update import compute_batch_gradients  # noqa: E402
from workers.worker import Worker  # noqa: E402

NOWHERE = "tcp://127.0.0.1:9"  # the loop never talks to the server


def _rate(loop, seconds: float) -> float:
    """Frames per CPU second of ``loop()`` (which returns frames) run for ``seconds``."""
    frames, t0 = 0, CPU_CLOCK()
    while CPU_CLOCK() - t0 < seconds:
        frames += loop()
    return frames / (CPU_CLOCK() - t0)


def _variants(cfg: TrainConfig, ns: list[int], precisions: list[str]):
    out = {}
    rng = np.random.default_rng(0)
    game_matches = [KernelMatch(cfg.game, cfg.opponent, seed=100 + g) for g in range(16)]
    game = BatchCollector(game_matches, cfg.t_max)

    def random_act(x, games):
        return rng.integers(6, size=len(games))

    out["game alone (N=16 kernel games, random actions)"] = \
        lambda: sum(len(s) for s in game.collect(random_act))

    plain = build_model(8, seed=0)
    one, batch = torch.rand(1, 28, 8, 8), torch.rand(cfg.t_max + 1, 28, 8, 8)

    def network_cost() -> int:
        with torch.inference_mode():
            for _ in range(cfg.t_max):
                plain(one)
        plain.zero_grad()
        o = plain(batch)
        (o.logits.sum() + o.value.sum()).backward()
        return cfg.t_max

    out["bare network cost (fwd b1/frame + fwd/bwd b21/20 frames)"] = network_cost

    old_model = build_model(8, seed=0)
    old_flat = FlatGradients(old_model)
    old_match = Match(cfg.game, cfg.opponent, seed=1)
    old_choose = network_chooser(old_model, np.random.default_rng(1))

    def previous() -> int:
        seg = collect(old_match, old_choose, cfg.t_max)
        compute_batch_gradients(old_model, [seg], cfg, "a3c", 800.0, old_flat)
        return len(seg)

    out["previous single-game worker (Python game)"] = previous
    for precision in precisions:
        for n in ns:
            worker = Worker(cfg.replace(envs_per_worker=n, precision=precision), "a3c",
                            f"bench-{n}", NOWHERE, seed=n)
            worker.model.load_state_dict(build_model(8, seed=0).state_dict())

            def whole(worker=worker) -> int:
                segments, _, _ = worker.play_and_learn()
                return sum(len(s) for s in segments)

            out[f"worker, N={n}, {precision}"] = whole
    return out


def bench_worker(ns: list[int], seconds: float, repeat: int, precisions: list[str]
                 ) -> dict[str, float]:
    torch.set_num_threads(1)
    pinned = pin_to_one_core()
    cfg = TrainConfig()
    variants = _variants(cfg, ns, precisions)
    for loop in variants.values():  # warm-up: compiled kernels, allocator, first episodes
        _rate(loop, 0.2)
    rates: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(repeat):
        for name, loop in variants.items():
            rates[name].append(_rate(loop, seconds))
    med = {name: statistics.median(r) for name, r in rates.items()}
    print(f"(a) A3C worker, {cfg.game} vs {cfg.opponent}, t_max {cfg.t_max}, one torch thread, "
          f"{'pinned to one core' if pinned else 'NOT pinned'}, CPU time, median of {repeat} "
          f"rounds x {seconds:g} s (variants in turn each round)")
    names = list(variants)
    game_name, net_name, prev_name = names[0], names[1], names[2]
    for name in names:
        r = rates[name]
        extra = ""
        if name.startswith("worker"):
            extra = (f"  x{med[name] / med[prev_name]:.2f} previous, "
                     f"x{med[name] / med[net_name]:.2f} bare network, "
                     f"{med[name] / med[game_name]:.3f} of game alone")
        print(f"    {name:58s} {med[name]:8.0f} frames/s ({1e6 / med[name]:6.0f} us/frame; "
              f"rounds {min(r):.0f}-{max(r):.0f}){extra}")
    return med


def memory_of(n: int | None) -> int:
    """Peak RSS (KiB) of a fresh process that builds one worker with N games and runs 5
    updates (None: imports the same modules and builds nothing)."""
    code = ("import resource, sys, torch; torch.set_num_threads(1);"
            "sys.path.insert(0, '.');"
            "from workers.config import TrainConfig; from workers.worker import Worker;"
            "import env.compiled.kernel_obs;"
            f"n = {n!r};\n"
            "if n is not None:\n"
            "    w = Worker(TrainConfig(envs_per_worker=n), 'a3c', 'm', 'tcp://127.0.0.1:9', 1)\n"
            "    [w.play_and_learn() for _ in range(5)]\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=300, check=True)
    return int(out.stdout.strip().splitlines()[-1])


def bench_memory(ns: list[int]) -> None:
    base = memory_of(None)
    print(f"(m) peak RSS of one worker process after 5 updates (imports alone: "
          f"{base / 1024:.1f} MiB)")
    for n in ns:
        rss = memory_of(n)
        print(f"    N={n:<3d} {rss / 1024:7.1f} MiB  (+{(rss - base) / 1024:.1f} MiB over the "
              f"imports)")


def _read_stats(run_dir: Path):
    from parameter_server.client import ServerTimeout, read_stats

    info = run_dir / "server.json"
    if not info.exists():
        return None
    try:
        return read_stats(json.loads(info.read_text())["stats_endpoint"], timeout_s=5.0)
    except (ServerTimeout, ValueError, KeyError):
        return None


def _role_frames(snap) -> dict[str, int]:
    return {role: int(r.get("frames", 0)) for role, r in snap.get("roles", {}).items()}


def train_rates(workers: int, demonstrators: int, n: int, window_s: float, tmp: Path,
                precision: str = "fp32") -> tuple[float, dict[str, float]]:
    """Total and per-role frames/s of ``pi-a3c train`` over a window that starts once every
    worker has pushed."""
    run_dir = tmp / f"train-{workers}-{demonstrators}-{n}-{precision}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "train", "--workers", str(workers), "--demonstrators",
         str(demonstrators), "--envs-per-worker", str(n), "--precision", precision,
         "--duration", f"{window_s + 120:g}s",
         "--run-dir", str(run_dir), "--progress-every", "3600", "--checkpoint-every", "3600"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while True:
            snap = _read_stats(run_dir)
            if snap and sum(w["accepted"] > 0 for w in snap["workers"].values()) \
                    == workers + demonstrators:
                break
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"train did not start; see {run_dir / 'logs'}")
            time.sleep(0.2)
        t0, f0, r0 = time.perf_counter(), snap["frames"], _role_frames(snap)
        time.sleep(window_s)
        snap = _read_stats(run_dir)
        dt = time.perf_counter() - t0
        r1 = _role_frames(snap)
        return (snap["frames"] - f0) / dt, {k: (r1[k] - r0.get(k, 0)) / dt for k in r1}
    finally:
        proc.terminate()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def bench_train(ns: list[int], window_s: float, precisions: list[str]) -> None:
    print(f"(b) pi-a3c train, mini vs static, wall time over a {window_s:g} s window after "
          f"every worker pushed")
    with tempfile.TemporaryDirectory() as tmp:
        for workers, demos in ((2, 0), (1, 1)):
            for precision in precisions:
                for n in ns:
                    total, roles = train_rates(workers, demos, n, window_s, Path(tmp),
                                               precision)
                    per_role = ", ".join(f"{role} {fps:.0f}"
                                         for role, fps in sorted(roles.items()))
                    print(f"    --workers {workers} --demonstrators {demos} --envs-per-worker "
                          f"{n:<3d} --precision {precision}: {total:7.0f} frames/s in total "
                          f"({per_role})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ns", default="1,2,4,8,16,32", help="games per worker for (a), (m)")
    parser.add_argument("--seconds", type=float, default=2.0,
                        help="CPU seconds per variant per round in (a)")
    parser.add_argument("--repeat", type=int, default=3, help="rounds of (a) (median kept)")
    parser.add_argument("--train-seconds", type=float, default=20.0,
                        help="measurement window per train run")
    parser.add_argument("--train-ns", default="1,16", help="games per worker for (b)")
    parser.add_argument("--skip-train", action="store_true")
    parser.add_argument("--skip-memory", action="store_true")
    parser.add_argument("--skip-worker", action="store_true", help="leave out (a)")
    parser.add_argument("--precisions", default=None,
                        help="workers' precisions for (a) and (b) (default: fp32, and bf16 "
                        "too where the CPU has bfloat16 matrix units)")
    args = parser.parse_args()
    precisions = (args.precisions.split(",") if args.precisions
                  else ["fp32", "bf16"] if native_bf16() else ["fp32"])
    print(f"machine: {machine_description()}")
    ns = [int(n) for n in args.ns.split(",")]
    if not args.skip_train:
        # (b) first: (a) pins this process to one core, which its children would inherit.
        bench_train([int(n) for n in args.train_ns.split(",")], args.train_seconds, precisions)
    if not args.skip_memory:
        bench_memory(ns)
    if not args.skip_worker:
        bench_worker(ns, args.seconds, args.repeat, precisions)


if __name__ == "__main__":
    main()
