"""The search with policy rollouts (PI-A3C-NN), compiled except for the network.

`mcts.py`'s policy search runs simulations in lockstep waves of ``policy_batch``: every
simulation of a wave walks the tree (visits counted on the way down, so that the wave
spreads), then the rollouts of the wave step together, one batched network call per step
for our agent's actions (opponents uniform), and the wave's values are backed up. This is
the same algorithm with the game in the compiled kernel: the tree walk of a whole wave is
one kernel call (`descend_wave`), each rollout step is one encoder call
(`env.compiled.kernel_obs.state_planes_into`, the planes with true abilities that
`FeatureEncoder.encode_state` writes), one call of the network and one kernel call
(`policy_step`), and the backup is one more (`backup_wave`). Python is left with the loop
over the wave's steps and the network itself.

The Python search spends most of a policy move in `env.step` and in encoding (measured in
`benchmarks/bench_policy_rollouts.py`); here a move costs about the network's calls:
``depth`` per wave. The random numbers come from the compiled search's xorshift32 stream,
so for a seed the two engines make different (equally distributed) choices.
"""
from __future__ import annotations

import random
import time

import numpy as np

from env.constants import NUM_ACTIONS
from env.compiled.kernel import (C_AGENTS, C_SIZE, Workspace, layout, njit, pack,
                                 step_inplace)
from env.compiled.kernel_obs import StatePlanes
from env.features import NUM_PLANES
from env.state import State

from .jit_search import (_Tree, _below, _leaf_progress, _legal, _next, _rollout_start,
                         _tree_action, _value, seed_of)
from .progress import enemies_of, root_costs

CACHE_DEPENDS = ("env/compiled/kernel.py", "env/constants.py", "planner_service/jit_search.py",
                 "env/compiled/rule_based.py", "planner_service/progress.py")
"""Compiled against the kernel's step and the compiled search's helpers (which call the
compiled rule-based agent and the progress leaf): a change there must recompile here."""

_UNDECIDED = 2.0
"""`jit_search._value`'s mark of a simulation whose game goes on with our agent alive."""


@njit(cache=True, nogil=True)
def descend_wave(cfg, nb, root, me, size, c, rng, visits, values, children, counters, work,
                 acts, legal, leaves, paths, plens, ts, ends, ints, cells, rewards, deaths,
                 progress, enemies, start_cells, start_cell):
    """Walk the tree ``size`` times from ``root`` (node 0), as `mcts._Search._descend` with
    uniform opponents: select by UCB, expand one untried action, count visits on the way
    down. Walk ``w`` leaves its state in ``leaves[w]``, its path in ``paths[w, :plens[w]]``,
    its steps in ``ts[w]`` and in ``ends[w]`` the terminal value it met, or
    `_UNDECIDED` (a rollout is due). With ``progress`` > 0 the enemies' cells and ours where
    the rollout begins go to ``start_cells[w]`` and ``start_cell[w]``."""
    state_size = cfg[C_SIZE]
    num_agents = cfg[C_AGENTS]
    for w in range(size):
        for k in range(state_size):
            work[k] = root[k]
        node = 0
        visits[0] += 1
        paths[w, 0] = 0
        plen = 1
        t = 0
        value = _UNDECIDED
        while True:
            nlegal = _legal(cfg, nb, work, me, legal)
            action, child, expanded = _tree_action(node, nlegal, legal, children, visits,
                                                   values, c, rng, counters)
            for i in range(num_agents):
                acts[i] = _below(rng, 6)
            acts[me] = action
            done = step_inplace(cfg, nb, work, acts, ints, cells, rewards, deaths)
            counters[1] += 1
            visits[child] += 1
            paths[w, plen] = child
            plen += 1
            t += 1
            value = _value(cfg, work, me, done, rewards)
            if value != _UNDECIDED or expanded:
                break
            node = child
        for k in range(state_size):
            leaves[w, k] = work[k]
        plens[w] = plen
        ts[w] = t
        ends[w] = value
        if value == _UNDECIDED and progress > 0.0:
            start_cell[w] = _rollout_start(cfg, work, me, enemies, start_cells[w])


@njit(cache=True, nogil=True)
def policy_step(cfg, nb, leaves, live, count, probs, me, rng, acts, ints, cells, rewards,
                deaths, ends, ks, k, counters):
    """One rollout step of the walks ``live[:count]``: our agent draws from its row of
    ``probs`` (the network's, in ``live``'s order; negative entries count as 0, an all-zero
    row as uniform), every other agent uniformly. A walk whose game is decided gets its
    value in ``ends`` and its step ``k`` in ``ks``; the rest stay in ``live``, in order.
    Returns how many."""
    num_agents = cfg[C_AGENTS]
    kept = 0
    for j in range(count):
        w = live[j]
        for i in range(num_agents):
            acts[i] = _below(rng, 6)
        total = 0.0
        for a in range(NUM_ACTIONS):
            p = probs[j, a]
            if p > 0.0:
                total += p
        if total > 0.0:
            u = (_next(rng) / 4294967296.0) * total
            pick = NUM_ACTIONS - 1
            run = 0.0
            for a in range(NUM_ACTIONS):
                p = probs[j, a]
                if p > 0.0:
                    run += p
                    if u < run:
                        pick = a
                        break
            acts[me] = pick
        else:
            acts[me] = _below(rng, NUM_ACTIONS)
        done = step_inplace(cfg, nb, leaves[w], acts, ints, cells, rewards, deaths)
        counters[1] += 1
        v = _value(cfg, leaves[w], me, done, rewards)
        if v != _UNDECIDED:
            ends[w] = v
            ks[w] = k
        else:
            live[kept] = w
            kept += 1
    return kept


@njit(cache=True, nogil=True)
def backup_wave(cfg, nb, size, depth, discount, values, leaves, paths, plens, ts, ends, ks,
                progress, enemies, start_cells, start_cell, alive_end, root_alive,
                root_cost_of, targets, dist):
    """Back up each walk's value along its path, discounted over the steps between a node
    and the event (`mcts._Search._backup`). A rollout that reached ``depth`` undecided is
    worth 0, or its progress with ``progress`` > 0 (`jit_search._leaf_progress`)."""
    for w in range(size):
        value = ends[w]
        t = ts[w] + ks[w]
        if value == _UNDECIDED:
            value = 0.0
            t = ts[w] + depth
            if progress > 0.0:
                value = _leaf_progress(cfg, nb, leaves[w], start_cell[w], enemies,
                                       start_cells[w], alive_end, root_alive, root_cost_of,
                                       progress, targets, dist)
        if value != 0.0:
            for d in range(plens[w]):
                values[paths[w, d]] += value * discount ** (t - d)


class _Wave:
    """The arrays of one wave of walks and rollouts, reused across the waves of a move."""

    def __init__(self, size: int, state_size: int, max_path: int, num_enemies: int,
                 n: int) -> None:
        self.leaves = np.zeros((size, state_size), dtype=np.int32)  # packed states, as `pack`
        self.paths = np.zeros((size, max_path), dtype=np.int64)
        self.plens = np.zeros(size, dtype=np.int64)
        self.ts = np.zeros(size, dtype=np.int64)
        self.ks = np.zeros(size, dtype=np.int64)
        self.ends = np.zeros(size, dtype=np.float64)
        self.live = np.zeros(size, dtype=np.int64)
        # Exactly one column per enemy: `progress_of` reads as many as there are.
        self.start_cells = np.zeros((size, num_enemies), dtype=np.int64)
        self.start_cell = np.zeros(size, dtype=np.int64)
        self.features = np.zeros((size, NUM_PLANES, n, n), dtype=np.float32)


def jit_policy_search(state: State, agent_id: int, config, rand: random.Random, policy_fn,
                      stop_at: float | None = None):
    """`mcts.search` with ``rollout_policy='policy'``, compiled but for ``policy_fn``
    (``features [B, 28, n, n] -> probs [B, 6]``). ``rand`` supplies the seed (one draw)."""
    from .settings import SearchResult, choose_action

    if policy_fn is None:
        raise ValueError("rollout_policy 'policy' needs a policy_fn")
    start = time.perf_counter()
    game = state.config
    lay = layout(game)
    cfg, nb = lay.cfg, lay.neighbors
    root = pack(state)
    work = root.copy()
    ws = Workspace(game)
    acts = np.zeros(game.num_agents, dtype=np.int64)
    legal = np.zeros(NUM_ACTIONS, dtype=np.int64)
    rng = np.array([seed_of(rand)], dtype=np.int64)
    counters = np.array([1, 0], dtype=np.int64)
    encoder = StatePlanes(game, agent_id)
    progress = float(config.leaf_progress)
    enemies = enemies_of(state, agent_id)
    dist = np.zeros(game.board_size ** 2, dtype=np.int64)
    if progress > 0:
        root_alive, root_cost_of = root_costs(state, agent_id, enemies, dist)
    else:
        root_alive = root_cost_of = np.zeros(len(enemies), dtype=np.int64)
    alive_end = np.zeros(len(enemies), dtype=np.int64)
    targets = np.zeros(len(enemies), dtype=np.int64)
    batch = config.policy_batch
    target = None if config.budget_ms is not None else config.rollouts
    end = stop_at
    if config.budget_ms is not None:
        budget_end = start + config.budget_ms / 1000.0
        end = budget_end if end is None else min(end, budget_end)
    tree = _Tree((target or 4096) + 1)
    # A walk's path holds at most one node per tree level, and the tree's size bounds the
    # levels: the wave's path width follows the tree's capacity.
    wave: _Wave | None = None
    done_sims = 0
    truncated = False
    while target is None or done_sims < target:
        if end is not None and done_sims > 0 and time.perf_counter() >= end:
            truncated = target is not None
            break
        size = batch if target is None else min(batch, target - done_sims)
        if counters[0] + size > tree.capacity:
            tree.grow(int(counters[0]) + size)
        max_path = tree.capacity + 1
        if wave is None or wave.paths.shape[1] < max_path:
            wave = _Wave(batch, len(root), max_path, len(enemies), game.board_size)
        descend_wave(cfg, nb, root, agent_id, size, float(config.c), rng, tree.visits,
                     tree.values, tree.children, counters, work, acts, legal, wave.leaves,
                     wave.paths, wave.plens, wave.ts, wave.ends, ws.ints, ws.cells,
                     ws.rewards, ws.deaths, progress, enemies, wave.start_cells,
                     wave.start_cell)
        wave.ks[:size] = 0
        count = 0
        for w in range(size):
            if wave.ends[w] == _UNDECIDED:
                wave.live[count] = w
                count += 1
        for k in range(1, config.depth + 1):
            if count == 0:
                break
            features = encoder.encode_rows(wave.leaves, wave.live, count, wave.features)
            probs = np.asarray(policy_fn(features), dtype=np.float64)
            if probs.shape != (count, NUM_ACTIONS) or not np.isfinite(probs).all():
                raise ValueError(f"policy_fn returned shape {probs.shape} (finite: "
                                 f"{bool(np.isfinite(probs).all())}), expected "
                                 f"{(count, NUM_ACTIONS)}")
            count = policy_step(cfg, nb, wave.leaves, wave.live, count, probs, agent_id, rng,
                                acts, ws.ints, ws.cells, ws.rewards, ws.deaths, wave.ends,
                                wave.ks, k, counters)
        backup_wave(cfg, nb, size, config.depth, float(config.discount), tree.values,
                    wave.leaves, wave.paths, wave.plens, wave.ts, wave.ends, wave.ks,
                    progress, enemies, wave.start_cells, wave.start_cell, alive_end,
                    root_alive, root_cost_of, targets, dist)
        done_sims += size
    kids = tree.children[0]
    visits = tuple(int(tree.visits[ch]) if ch >= 0 else 0 for ch in kids)
    qs = tuple(float(tree.values[ch] / tree.visits[ch]) if ch >= 0 and tree.visits[ch] else 0.0
               for ch in kids)
    action = choose_action(visits, qs, config.tie_break, rand.randrange)
    return SearchResult(action, visits, qs, int(counters[1]), done_sims,
                        time.perf_counter() - start, truncated, int(counters[0]))


__all__ = ["backup_wave", "descend_wave", "jit_policy_search", "policy_step"]
