"""The compiled search (`planner_service.jit_search`): bookkeeping, growth, and that the
compiled and the interpreted runs of the same code give the same result for a seed.
Its tactics (the escape board, the corridor, determinism) are in `test_mcts.py`, which runs
them on both engines."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import env
from planner_service.jit_search import _Tree
from planner_service.mcts import MCTSConfig, distinct_actions, search

ROOT = Path(__file__).resolve().parents[1]


def test_visits_add_up_and_only_distinct_actions_are_tried():
    s = env.new_game("mini", seed=11)
    r = search(s, 0, MCTSConfig(rollouts=120, depth=20), 5)
    assert sum(r.visits) == r.simulations == 120
    # At most one expansion per simulation (none when the walk ends in a terminal state).
    assert r.simulations // 2 < r.tree_nodes <= 121
    assert r.simulated_steps >= 120
    legal = set(distinct_actions(s, 0))
    assert all(v == 0 for a, v in enumerate(r.visits) if a not in legal)
    assert all(r.visits[a] > 0 for a in legal)


def test_a_budget_search_grows_its_tree_past_the_first_allocation():
    s = env.new_game("mini", seed=12)
    r = search(s, 0, MCTSConfig(budget_ms=120.0, depth=4), 1)
    assert r.simulations > 4096, r.simulations  # the first allocation holds 4096 nodes
    assert sum(r.visits) == r.simulations and 4096 < r.tree_nodes <= r.simulations + 1


def test_tree_growth_keeps_what_is_there():
    tree = _Tree(4)
    tree.visits[:] = [4, 3, 2, 1]
    tree.children[1, 2] = 3
    tree.grow(9)
    assert tree.capacity == 16
    assert list(tree.visits[:5]) == [4, 3, 2, 1, 0] and tree.children[1, 2] == 3
    assert (tree.children[4:] == -1).all() and len(tree.path) == 17


_SEARCH = """
import json, env
from planner_service.mcts import MCTSConfig, search
s = env.new_game("mini", seed=13)
r = search(s, 1, MCTSConfig(rollouts=40, depth=6), 77)
print(json.dumps([r.action, r.visits, r.q_values, r.simulated_steps]))
"""


def test_interpreted_and_compiled_runs_give_the_same_result():
    # NUMBA_DISABLE_JIT runs the kernels as plain Python: same integers, same float order.
    out = subprocess.run([sys.executable, "-c", _SEARCH], cwd=ROOT, capture_output=True,
                         text=True, timeout=120,
                         env={**os.environ, "NUMBA_DISABLE_JIT": "1"}, check=True)
    interpreted = json.loads(out.stdout)
    r = search(env.new_game("mini", seed=13), 1, MCTSConfig(rollouts=40, depth=6), 77)
    compiled = [r.action, list(r.visits), list(r.q_values), r.simulated_steps]
    assert interpreted[:2] == compiled[:2] and interpreted[3] == compiled[3]
    assert all(abs(a - b) < 1e-12 for a, b in zip(interpreted[2], compiled[2]))
