"""How fast stable-baselines3's PPO trains here (the [sb3] extra; experiments/sb3_baseline.py):
env steps per second of ``PPO.learn`` on the Gymnasium env (mini against Static, the
recipe's 8 envs in SB3's DummyVecEnv), with 1 torch thread (the baseline, as an A3C worker
has) and with more, and the ratio; the best of ``--repeats`` runs of each.

    .venv/bin/python benchmarks/bench_sb3.py                 # 1 vs 2 threads, 4,096 steps
    .venv/bin/python benchmarks/bench_sb3.py --threads 1,2 --steps 8192 --repeats 3
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import WALL_CLOCK, machine_description  # noqa: E402


def steps_per_s(threads: int, steps: int, envs: int) -> float:
    """Env steps per second of one ``learn(steps)`` with ``threads`` torch threads."""
    import torch

    from experiments.sb3_baseline import make_ppo, make_vec

    torch.set_num_threads(threads)
    env = make_vec("mini", "static", envs, seed=0, vec="dummy")
    try:
        model = make_ppo(env, seed=0)
        t0 = WALL_CLOCK()
        model.learn(steps)
        return model.num_timesteps / (WALL_CLOCK() - t0)
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", default="1,2", help="Torch thread counts; the first is "
                        "the baseline.")
    parser.add_argument("--steps", type=int, default=4096)
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    counts = [int(x) for x in args.threads.split(",")]
    print(machine_description())
    best = {}
    for threads in counts:
        runs = [steps_per_s(threads, args.steps, args.envs) for _ in range(args.repeats)]
        best[threads] = max(runs)
        print(f"{threads} thread(s): " + ", ".join(f"{r:.0f}" for r in runs)
              + f" env steps/s (best {best[threads]:.0f})")
    base = counts[0]
    for threads in counts[1:]:
        print(f"{threads} threads / {base}: {best[threads] / best[base]:.2f}x")


if __name__ == "__main__":
    main()
