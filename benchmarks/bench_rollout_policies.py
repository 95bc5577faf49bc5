"""The compiled search's rollout policies against random rollouts (issue 19).

Run:  .venv/bin/python benchmarks/bench_rollout_policies.py [--quick]

Prints, for ``mcts:75`` (random rollouts), ``mcts:75:rule-based`` and ``mcts:75:safe`` on the
same mid-game states of real rule-based games, at rollout depth 10 and 20: milliseconds per
move of the whole compiled search (each state's best of ``--repeat``, seed fixed per state
and repetition; the wall time `SearchResult.elapsed_s`), the simulated steps per second, and
each policy's ratio to the random-rollout move timed in this same run (the issue's goal:
<= 5x). States: ``mini`` (2 agents) and ``ffa`` (4 agents, where a rule-based step costs
four decisions). Pinned to one core.
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


import env  # noqa: E402
from bench_planner import bench_search, mid_game_states  # noqa: E402
from common import machine_description, pin_to_one_core  # noqa: E402
from planner_service.mcts import MCTSConfig, search  # noqa: E402

GOAL = 5.0
POLICIES = ("random", "rule-based", "safe")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer states")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    count = 4 if args.quick else 10
    print(f"machine: {machine_description()}")
    print(f"pinned to one core: {pin_to_one_core()}")
    for config in ("mini", "ffa"):
        # Steps 20-150; agents' seeds 4 apart per game (as the recorded figures were run).
        states = mid_game_states(count, seed=1, config=config, last_step=150, seed_stride=4)
        for policy in POLICIES:  # compile (or load) every kernel before timing
            search(states[0], 0, MCTSConfig(rollouts=2, depth=2, rollout_policy=policy), 0)
        print(f"\n{config}: {len(states)} states (steps {sorted(s.step_count for s in states)})"
              f" from rule-based games; 75 rollouts, compiled search, best of {args.repeat}")
        for depth in (10, 20):
            base = None
            for policy in POLICIES:
                ms, sps = bench_search(states, MCTSConfig(rollouts=75, depth=depth,
                                                          rollout_policy=policy), args.repeat)
                if policy == "random":
                    base = ms
                    note = "(baseline)"
                else:
                    ratio = ms / base
                    note = (f"x{ratio:5.2f} of random (goal <= x{GOAL:.0f}: "
                            f"{'met' if ratio <= GOAL else 'missed'})")
                name = "mcts:75" if policy == "random" else f"mcts:75:{policy}"
                print(f"  depth {depth:2d}  {name:<20} {ms:8.3f} ms/move  "
                      f"({sps:9.0f} steps/s)  {note}")


if __name__ == "__main__":
    main()
