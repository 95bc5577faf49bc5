"""How fast stable-baselines3's PPO trains here (the [sb3] extra; experiments/sb3_baseline.py):
env steps per second of ``PPO.learn`` on the Gymnasium env (mini against Static, the
recipe's 8 envs), for each setup of torch threads and SB3 vector env asked for, and each
one's ratio to the first (the baseline: 1 thread, the envs in process, as an A3C worker
runs); the best of ``--repeats`` runs of each.

    .venv/bin/python benchmarks/bench_sb3.py                 # 1 vs 2 threads, in process
    .venv/bin/python benchmarks/bench_sb3.py --setups 1:dummy,2:dummy,1:subproc --repeats 2
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import WALL_CLOCK, machine_description  # noqa: E402


def steps_per_s(threads: int, vec: str, steps: int, envs: int) -> float:
    """Env steps per second of one ``learn(steps)`` with ``threads`` torch threads and
    SB3's ``vec`` vector env (``dummy``: in process; ``subproc``: a process per env)."""
    import torch

    from experiments.sb3_baseline import make_ppo, make_vec

    torch.set_num_threads(threads)
    env = make_vec("mini", "static", envs, seed=0, vec=vec)
    try:
        model = make_ppo(env, seed=0)
        t0 = WALL_CLOCK()
        model.learn(steps)
        return model.num_timesteps / (WALL_CLOCK() - t0)
    finally:
        env.close()


def parse_setups(text: str) -> list[tuple[int, str]]:
    """``"1:dummy,2:dummy"`` -> [(1, "dummy"), (2, "dummy")]; a bare count means dummy."""
    setups = []
    for item in text.split(","):
        threads, _, vec = item.strip().partition(":")
        setups.append((int(threads), vec or "dummy"))
    return setups


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--setups", default="1:dummy,2:dummy",
                        help="THREADS:VEC pairs (VEC dummy or subproc); the first is the "
                             "baseline.")
    parser.add_argument("--steps", type=int, default=4096)
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    setups = parse_setups(args.setups)
    print(machine_description())
    best = {}
    for threads, vec in setups:
        runs = [steps_per_s(threads, vec, args.steps, args.envs) for _ in range(args.repeats)]
        best[threads, vec] = max(runs)
        print(f"{threads} thread(s), {vec}: " + ", ".join(f"{r:.0f}" for r in runs)
              + f" env steps/s (best {best[threads, vec]:.0f})")
    base = setups[0]
    for setup in setups[1:]:
        print(f"{setup[0]} thread(s), {setup[1]} / {base[0]} thread(s), {base[1]}: "
              f"{best[setup] / best[base]:.2f}x")


if __name__ == "__main__":
    main()
