"""What a PI-A3C-NN demonstrator's move costs: policy-network rollouts against the others.

Run:  .venv/bin/python benchmarks/bench_policy_rollouts.py [--quick]

Prints milliseconds per move of a 75-rollout, depth-10 search on the same mid-game states of
real rule-based games on mini, each state's best of ``--repeat``:

* ``mcts:75`` in the compiled search (the paper's random rollouts, the demonstrators'
  default engine) -- the baseline;
* the same search in the Python engine (``engine = "python"``);
* ``rollout_policy = "policy"`` (PI-A3C-NN: our agent's rollout moves drawn from a freshly
  initialised actor-critic network, the opponent random) with the network called once per
  rollout step for a wave of ``policy_batch`` rollouts run in lockstep: the default 8, and
  all 75 in one wave; each in the compiled search (`planner_service.jit_policy`: the tree,
  the steps and the encoding compiled, the network in between) and in the Python engine;
* one forward pass of the network on a batch of 8 and of 1, for scale.

Each figure's ratio is to the compiled random search timed in this same run. Pinned to one
core, torch on one thread (as a demonstrator process runs).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench_planner import bench_search, mid_game_states  # noqa: E402
from common import machine_description, pin_to_one_core  # noqa: E402
from env.features import NUM_PLANES  # noqa: E402
from planner_service.mcts import MCTSConfig, search  # noqa: E402
from workers.model import ActorCritic  # noqa: E402
from workers.rollout import policy_probabilities  # noqa: E402


def forward_ms(policy_fn, batch: int, n: int, calls: int = 200) -> float:
    """Milliseconds per call of ``policy_fn`` on ``batch`` mini-sized observations."""
    x = np.zeros((batch, NUM_PLANES, n, n), np.float32)
    policy_fn(x)
    start = time.perf_counter()
    for _ in range(calls):
        policy_fn(x)
    return 1000 * (time.perf_counter() - start) / calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer states")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"machine: {machine_description()}")
    print(f"pinned to one core: {pin_to_one_core()}")
    states = mid_game_states(4 if args.quick else 10, seed=1, config="mini", last_step=150,
                             seed_stride=4)
    policy_fn = policy_probabilities(ActorCritic(states[0].config.board_size).eval())
    base = MCTSConfig(rollouts=75, depth=10)
    search(states[0], 0, dataclasses.replace(base, rollouts=2, depth=2), 0)  # compile first
    print(f"\nmini: {len(states)} states (steps {sorted(s.step_count for s in states)}); "
          f"75 rollouts, depth 10, best of {args.repeat}")
    rows = [("mcts:75, compiled", dataclasses.replace(base, engine="jit"), None),
            ("mcts:75, Python engine", dataclasses.replace(base, engine="python"), None)]
    for engine, label in (("jit", "compiled"), ("python", "Python")):
        for batch in (8, 75):
            rows.append((f"policy, waves of {batch}, {label}",
                         dataclasses.replace(base, rollout_policy="policy", policy_batch=batch,
                                             engine=engine),
                         policy_fn))
    # Compile (or load) the policy kernels before the clock runs.
    search(states[0], 0, dataclasses.replace(rows[2][1], rollouts=2, depth=2), 0, policy_fn)
    baseline = None
    for name, config, fn in rows:
        ms, _ = bench_search(states, config, args.repeat, fn)
        note = "(baseline)" if baseline is None else f"x{ms / baseline:7.1f} of the baseline"
        baseline = ms if baseline is None else baseline
        print(f"  {name:<32} {ms:9.2f} ms/move  {note}")
    n = states[0].config.board_size
    for batch in (8, 1):
        ms = forward_ms(policy_fn, batch, n)
        print(f"  network forward, batch {batch:<2}        {ms:9.3f} ms")


if __name__ == "__main__":
    main()
