"""The UCT search of `planner_service.mcts`, compiled: tree, rollouts and step in one kernel.

Same algorithm, same choices as the Python search (read `mcts.py`'s docstring): an open-loop
tree over our agent's distinct actions, opponents' actions drawn uniformly at every
simulation, expansion of one node per simulation, a depth-limited uniformly random rollout,
the discounted terminal value backed up along the path, and the most visited root child
chosen. What differs is only how: the tree is a set of flat arrays (visits, values, a child
index per action), the game is the packed in-place `env.compiled.kernel` step, and random numbers
come from a xorshift32 generator carried in an array (deterministic for a seed, identical
with and without the JIT). The Python search memoizes child states; here a step costs less
than the lookup would, so there is no memo.

Three rollout policies run here (`ROLLOUT_CODES`), each deciding the opponents' actions
along the tree path and every agent's action in the rollout, as in `mcts.py`:

* ``random``: uniform over the six actions (the paper);
* ``rule-based``: every agent is the rule-based agent, compiled (`env.compiled.rule_based`),
  on what its own observation shows, with a fresh memory each simulation;
* ``safe``: uniform over the actions the escape check keeps (`env.safety.safe_actions`,
  compiled: `env.compiled.rule_based.safe_packed`).

``policy`` (a network call per step) runs in `jit_policy`, which drives these kernels' helpers
in waves around the network. A policy is one branch of
`_policy_actions`: a new one adds a code there and a name in `ROLLOUT_CODES`.
"""
from __future__ import annotations

import math
import random
import time

import numpy as np

from env.constants import LAY_BOMB, NUM_ACTIONS, RIGID, RULE_WARINESS, STOP, WOOD
from env.compiled.kernel import (AGENT_ALIVE, AGENT_AMMO, AGENT_FIELDS, AGENT_POSITION,
                                 BOMB_FIELDS, BOMB_POSITION, C_AGENT, C_AGENTS, C_BOARD,
                                 C_BOMB, C_N, C_SIZE, H_BOMBS, Workspace, layout, njit, pack,
                                 step_inplace)
from env.compiled.rule_based import (MEM_COUNT, MEM_LEN, MEM_VIEW, board_masks, decide_packed,
                                   new_memory, new_scratch, safe_packed)
from env.state import State

from .progress import enemies_of, progress_of, root_costs

CACHE_DEPENDS = ("env/compiled/kernel.py", "env/constants.py", "env/compiled/rule_based.py",
                 "planner_service/progress.py")
"""Compiled against the kernel's and the compiled rule-based agent's functions and
constants: a change there must recompile here (`env.compiled.jit_cache.refresh_caches`)."""

ROLLOUT_CODES = {"random": 0, "rule-based": 1, "safe": 2}
"""The rollout policies this search runs, by the code `simulate` takes."""
_RANDOM, _RULE_BASED, _SAFE = 0, 1, 2
_MEM_COUNT, _MEM_VIEW = MEM_COUNT, MEM_VIEW

_NONE = np.zeros(0, dtype=np.int64)
"""The progress leaf's arrays when it is off (`simulate` reads them only when it is on)."""
_MASK32 = 0xFFFFFFFF
CHUNK = 16
"""Simulations per kernel call when a deadline or budget must be checked between calls."""


@njit(cache=True, nogil=True)
def _next(rng):
    """xorshift32 (Marsaglia): the next 32-bit value; the state lives in ``rng[0]``."""
    x = rng[0]
    x ^= (x << 13) & 0xFFFFFFFF
    x ^= x >> 17
    x ^= (x << 5) & 0xFFFFFFFF
    rng[0] = x
    return x


@njit(cache=True, nogil=True)
def _below(rng, k):
    """Uniform integer in ``0..k-1``."""
    return (_next(rng) * k) >> 32


@njit(cache=True, nogil=True)
def _legal(cfg, nb, s, me, out):
    """`mcts.distinct_actions` on a packed state: Stop, moves not into rigid or wood, and
    Bomb with ammo and no bomb on the cell. Returns how many were written to ``out``."""
    board, a = cfg[C_BOARD], cfg[C_AGENT] + AGENT_FIELDS * me
    pos = s[a + AGENT_POSITION]
    out[0] = STOP
    count = 1
    for d in range(1, 5):
        t = nb[pos, d]
        if t >= 0:
            code = s[board + t]
            if code != RIGID and code != WOOD:
                out[count] = d
                count += 1
    if s[a + AGENT_AMMO] > 0:
        # The bomb check written out, not `env.compiled.kernel.bomb_at`: a call with array arguments
        # in this hot loop keeps numba's reference counting (measured ~5% of a search).
        bombs = cfg[C_BOMB]
        free = True
        for j in range(s[H_BOMBS]):
            if s[bombs + BOMB_FIELDS * j + BOMB_POSITION] == pos:
                free = False
                break
        if free:
            out[count] = LAY_BOMB
            count += 1
    return count


@njit(cache=True, nogil=True, inline="always")
def _tree_action(node, nlegal, legal, children, visits, values, c, rng, counters):
    """One tree step's choice at ``node`` among ``legal[:nlegal]``: an untried action drawn
    uniformly, given a new child node (``counters[0]`` counts the nodes), else the UCB-best
    child (an unvisited one first). Returns (action, child, expanded). Inlined (numba IR)
    into the simulation loops of this search and of `jit_policy`, so the hot loop pays no
    call with array arguments."""
    untried = 0
    for m in range(nlegal):
        if children[node, legal[m]] < 0:
            untried += 1
    if untried > 0:
        pick = _below(rng, untried)
        action = -1
        for m in range(nlegal):
            if children[node, legal[m]] < 0:
                if pick == 0:
                    action = legal[m]
                    break
                pick -= 1
        child = counters[0]
        counters[0] += 1
        children[node, action] = child
        return action, child, True
    log_n = math.log(visits[node]) if visits[node] > 0 else 0.0
    action = -1
    best = -1e300
    for m in range(nlegal):
        a = legal[m]
        ch = children[node, a]
        if visits[ch] == 0:
            action = a
            break
        score = values[ch] / visits[ch] + c * math.sqrt(log_n / visits[ch])
        if score > best:
            best = score
            action = a
    return action, children[node, action], False


@njit(cache=True, nogil=True)
def _policy_actions(policy, cfg, nb, masks, s, rng, memories, iw, uw, acts):
    """Every agent's action on ``s`` under rollout policy ``policy`` into ``acts`` (dead
    agents Stop, except under ``random``, which draws for every agent as it always has)."""
    num_agents = cfg[C_AGENTS]
    if policy == _RANDOM:
        for i in range(num_agents):
            acts[i] = _below(rng, 6)
        return
    for i in range(num_agents):
        if s[cfg[C_AGENT] + AGENT_FIELDS * i + AGENT_ALIVE] == 0:
            acts[i] = STOP
        elif policy == _RULE_BASED:
            acts[i] = decide_packed(cfg, nb, masks, s, memories[i], iw, uw)
        else:  # _SAFE: uniform over the actions that keep an escape
            mask = safe_packed(cfg, nb, masks, s, i, memories[i, _MEM_VIEW], iw, uw)
            count = 0
            for a in range(NUM_ACTIONS):
                count += mask >> a & 1
            k = _below(rng, count)
            for a in range(NUM_ACTIONS):
                if mask >> a & 1:
                    if k == 0:
                        acts[i] = a
                        break
                    k -= 1


@njit(cache=True, nogil=True)
def _value(cfg, s, me, done, rewards):
    """-1 if our agent died, +1 if the game ended with it winning, 0 if it ended otherwise;
    2.0 (not a value) while the game goes on with our agent alive."""
    if s[cfg[C_AGENT] + AGENT_FIELDS * me + AGENT_ALIVE] == 0:
        return -1.0
    if done:
        return 1.0 if rewards[me] == 1 else 0.0
    return 2.0


@njit(cache=True, nogil=True)
def _rollout_start(cfg, s, me, enemies, start_cells):
    """Where the enemies stand in ``s``, the state a rollout starts from, into
    ``start_cells`` (-1 for a dead one); returns our agent's cell (alive: `_value` ended
    the simulation otherwise)."""
    for k in range(len(enemies)):
        e = cfg[C_AGENT] + AGENT_FIELDS * enemies[k]
        start_cells[k] = s[e + AGENT_POSITION] if s[e + AGENT_ALIVE] != 0 else -1
    return s[cfg[C_AGENT] + AGENT_FIELDS * me + AGENT_POSITION]


@njit(cache=True, nogil=True)
def _leaf_progress(cfg, nb, s, cell, enemies, start_cells, alive_end, root_alive, root_costs,
                   weight, targets, dist):
    """`progress.progress_of` of a rollout that began with our agent on ``cell`` and the
    enemies on ``start_cells`` (`_rollout_start`) and ended undecided in ``s``."""
    for k in range(len(enemies)):
        alive_end[k] = s[cfg[C_AGENT] + AGENT_FIELDS * enemies[k] + AGENT_ALIVE] != 0
    n = cfg[C_N]
    b0 = cfg[C_BOARD]
    return progress_of(s[b0:b0 + n * n], nb, n, cell, start_cells, alive_end, root_alive,
                       root_costs, weight, targets, dist)


@njit(cache=True, nogil=True)
def simulate(cfg, nb, root, me, count, depth, c, discount, rng, visits, values, children,
             counters, work, acts, legal, path, ints, cells, rewards, deaths, policy, masks,
             memories, iw, uw, progress, enemies, root_alive, root_costs, start_cells,
             alive_end, targets, dist):
    """Run ``count`` simulations on the tree in (visits, values, children); node 0 is the
    root. ``counters`` holds [nodes, simulated steps]; arrays must have room for ``count``
    more nodes. ``policy`` is the rollout policy's code (`ROLLOUT_CODES`); ``masks``,
    ``memories`` (one rule-based agent memory per agent) and the scratch ``iw``, ``uw``
    (`env.compiled.rule_based.new_scratch`) serve the policies that read the board.
    ``progress`` > 0 values a rollout that reaches ``depth`` undecided by
    `progress.progress_of` (the enemies' ids ``enemies`` and, per enemy, ``root_alive`` and
    ``root_costs`` from `progress.root_costs`; ``start_cells``, ``alive_end``, ``targets``
    and ``dist`` are scratch). Returns nothing; everything is in the arrays."""
    size = cfg[C_SIZE]
    num_agents = cfg[C_AGENTS]
    for _ in range(count):
        for k in range(size):
            work[k] = root[k]
        for i in range(num_agents):
            memories[i, _MEM_COUNT] = 0  # a fresh rule-based agent each simulation
        node = 0
        visits[0] += 1
        path[0] = 0
        plen = 1
        t = 0
        value = 2.0
        while True:
            nlegal = _legal(cfg, nb, work, me, legal)
            action, child, expanded = _tree_action(node, nlegal, legal, children, visits,
                                                   values, c, rng, counters)
            _policy_actions(policy, cfg, nb, masks, work, rng, memories, iw, uw, acts)
            acts[me] = action
            done = step_inplace(cfg, nb, work, acts, ints, cells, rewards, deaths)
            counters[1] += 1
            visits[child] += 1
            path[plen] = child
            plen += 1
            t += 1
            value = _value(cfg, work, me, done, rewards)
            if value != 2.0 or expanded:
                break
            node = child
        if value == 2.0:
            value = 0.0
            ended = False
            start_cell = -1
            if progress > 0.0:
                start_cell = _rollout_start(cfg, work, me, enemies, start_cells)
            for k in range(1, depth + 1):
                _policy_actions(policy, cfg, nb, masks, work, rng, memories, iw, uw, acts)
                done = step_inplace(cfg, nb, work, acts, ints, cells, rewards, deaths)
                counters[1] += 1
                v = _value(cfg, work, me, done, rewards)
                if v != 2.0:
                    value = v
                    t += k
                    ended = True
                    break
            if not ended:
                t += depth
                if progress > 0.0:
                    value = _leaf_progress(cfg, nb, work, start_cell, enemies, start_cells,
                                           alive_end, root_alive, root_costs, progress,
                                           targets, dist)
        if value != 0.0:
            for d in range(plen):
                values[path[d]] += value * discount ** (t - d)


class _Tree:
    """The arrays of one search, grown when a time budget needs more nodes."""

    def __init__(self, capacity: int) -> None:
        self.visits = np.zeros(capacity, dtype=np.int64)
        self.values = np.zeros(capacity, dtype=np.float64)
        self.children = np.full((capacity, NUM_ACTIONS), -1, dtype=np.int64)
        self.path = np.zeros(capacity + 1, dtype=np.int64)

    @property
    def capacity(self) -> int:
        return len(self.visits)

    def grow(self, need: int) -> None:
        cap = self.capacity
        while cap < need:
            cap *= 2
        extra = cap - self.capacity
        self.visits = np.concatenate([self.visits, np.zeros(extra, np.int64)])
        self.values = np.concatenate([self.values, np.zeros(extra, np.float64)])
        self.children = np.concatenate([self.children, np.full((extra, NUM_ACTIONS), -1,
                                                               np.int64)])
        self.path = np.zeros(cap + 1, dtype=np.int64)


def seed_of(rand: random.Random) -> int:
    """A nonzero 32-bit xorshift state drawn from ``rand`` (xorshift's one forbidden state
    is 0)."""
    return rand.getrandbits(32) or 0x9E3779B9


def jit_search(state: State, agent_id: int, config, rand: random.Random,
               stop_at: float | None = None):
    """`mcts.search` for the ``random``, ``rule-based`` and ``safe`` rollout policies,
    compiled. ``config`` is an `MCTSConfig`; ``rand`` supplies the seed (one draw, and one
    more per agent for the rule-based agents' streams)."""
    from .settings import SearchResult, choose_action

    start = time.perf_counter()
    lay = layout(state.config)
    cfg, nb = lay.cfg, lay.neighbors
    root = pack(state)
    work = root.copy()
    ws = Workspace(state.config)
    acts = np.zeros(state.config.num_agents, dtype=np.int64)
    legal = np.zeros(NUM_ACTIONS, dtype=np.int64)
    rng = np.array([seed_of(rand)], dtype=np.int64)
    policy = ROLLOUT_CODES[config.rollout_policy]
    n_agents = state.config.num_agents
    memories = np.zeros((n_agents, MEM_LEN), dtype=np.int64)
    if policy == _RULE_BASED or policy == _SAFE:
        for i in range(n_agents):
            new_memory(i, state.config, RULE_WARINESS,
                       rand.getrandbits(63) if policy == _RULE_BASED else 0, memories[i])
    masks = board_masks(state.config.board_size)
    iw, uw = new_scratch(state.config.board_size)
    counters = np.array([1, 0], dtype=np.int64)
    if config.leaf_progress > 0:
        enemies = enemies_of(state, agent_id)
        dist = np.zeros(state.config.board_size ** 2, dtype=np.int64)
        root_alive, root_cost_of = root_costs(state, agent_id, enemies, dist)
        start_cells, alive_end, targets = (np.zeros(len(enemies), dtype=np.int64)
                                           for _ in range(3))
    else:  # never read without a progress leaf: nothing to compute or allocate per search
        enemies = dist = root_alive = root_cost_of = start_cells = alive_end = targets = _NONE
    target = None if config.budget_ms is not None else config.rollouts
    end = stop_at
    if config.budget_ms is not None:
        budget_end = start + config.budget_ms / 1000.0
        end = budget_end if end is None else min(end, budget_end)
    tree = _Tree((target or 4096) + 1)
    done_sims = 0
    truncated = False
    while target is None or done_sims < target:
        if end is not None and done_sims > 0 and time.perf_counter() >= end:
            truncated = target is not None
            break
        count = CHUNK if end is not None else target - done_sims
        if target is not None:
            count = min(count, target - done_sims)
        if counters[0] + count > tree.capacity:
            tree.grow(int(counters[0]) + count)
        simulate(cfg, nb, root, agent_id, count, config.depth, float(config.c),
                 float(config.discount), rng, tree.visits, tree.values, tree.children,
                 counters, work, acts, legal, tree.path, ws.ints, ws.cells, ws.rewards,
                 ws.deaths, policy, masks, memories, iw, uw, float(config.leaf_progress),
                 enemies, root_alive, root_cost_of, start_cells, alive_end, targets, dist)
        done_sims += count
    kids = tree.children[0]
    visits = tuple(int(tree.visits[ch]) if ch >= 0 else 0 for ch in kids)
    qs = tuple(float(tree.values[ch] / tree.visits[ch]) if ch >= 0 and tree.visits[ch] else 0.0
               for ch in kids)
    # The most visited, then the highest Q, then config.tie_break (no visits at all: Stop,
    # or a draw).
    action = choose_action(visits, qs, config.tie_break, rand.randrange)
    return SearchResult(action, visits, qs, int(counters[1]), done_sims,
                        time.perf_counter() - start, truncated, int(counters[0]))


def warm_up() -> float:
    """Compile (or load from numba's cache) the kernels; returns the seconds it took. A
    planner process calls this at start so its first real request is not the slow one."""
    from env import new_game

    from .settings import MCTSConfig

    t0 = time.perf_counter()
    jit_search(new_game("mini", 0), 0, MCTSConfig(rollouts=2, depth=2), random.Random(0))
    # The progress leaf's functions too (their root call reads a uint8 board).
    jit_search(new_game("mini", 0), 0, MCTSConfig(rollouts=2, depth=2, leaf_progress=0.5),
               random.Random(0))
    return time.perf_counter() - t0


__all__ = ["CHUNK", "ROLLOUT_CODES", "jit_search", "seed_of", "simulate", "warm_up"]
