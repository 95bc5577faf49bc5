"""A progress value for rollouts that reach the depth limit with nothing decided.

Against an opponent that waits (Static), or from a start far from it (mini's main
diagonal: wood all the way), no affordable rollout reaches an outcome, so every root action
is worth 0 and the search's choice is its tie rule or rollout noise. The progress value
(`MCTSConfig.leaf_progress`, a named variant, not in the paper) scores such a leaf by how
much nearer the nearest living enemy it is than the root was, in the cost of a path that
may run through wood:

* a rigid wall cannot be crossed;
* a wooden box costs `WOOD_COST` steps (a bomb must clear it: lay, step away, wait);
* every other cell, one step (bombs and flames pass in a few steps).

The leaf's value is ``weight * (cost at the root - cost at the leaf) / (2 n)``: moving one
cell nearer on an 8 x 8 board is worth ``weight / 16``, against an outcome's 1. Both costs
are to the same enemies, those still alive at the leaf; each enemy that died since the root
adds ``weight`` (a kill that did not end the game, in ffa and team games), and the sum is
cut to ``[-weight, weight]``.

The leaf's cost is measured from where the agents stood when the rollout began (the tree's
node: the moves the search chose) over the board the rollout left (the wood its bombs
cleared): the rollout's own random steps would otherwise add a random walk of several cells
to every value, as large as the one cell a move gains (measured: with the rollout's end
positions, replans at a main-diagonal start chose a move nearer the enemy 2 times in 5).

A hand-made stand-in for a learned critic (`MCTSConfig.leaf_value`) that costs a few
microseconds, so it runs inside the compiled search. Both engines call `progress_of` on the
same arrays, so they value a leaf alike.
"""
from __future__ import annotations

import numpy as np

from env.compiled.kernel import layout, njit
from env.constants import RIGID, WOOD
from env.state import State

CACHE_DEPENDS = ("env/constants.py", "env/compiled/kernel.py")
"""Reads the game's cell codes (numba folds them in): `env.compiled.jit_cache`."""
WOOD_COST = 3
"""Steps a wooden box on the path costs: it must be bombed before it can be crossed."""
UNREACHABLE = 1 << 30
"""The cost when no living enemy can be reached (walled off, or none left)."""


@njit(cache=True, nogil=True)
def enemy_cost(board, nb, start, targets, ntargets, dist):
    """The cheapest path cost from cell ``start`` to the nearest of ``targets[:ntargets]``
    (cells), over ``board`` (cell codes, one per cell) with ``nb`` the kernel's neighbour
    table (`env.compiled.kernel.Layout.neighbors`): rigid walls closed, wood `WOOD_COST`,
    every other cell 1. ``dist`` is scratch of one int per cell. Sweeps of relaxation,
    forward and backward in turn, until nothing changes (Bellman-Ford; the alternating
    order carries a cost across the board in both directions within a pass, so a few passes
    settle boards this small). `UNREACHABLE` when no target can be reached."""
    cells = len(board)
    for k in range(cells):
        dist[k] = UNREACHABLE
    dist[start] = 0
    changed = True
    forward = True
    while changed:
        changed = False
        for i in range(cells):
            cell = i if forward else cells - 1 - i
            d = dist[cell]
            if d == UNREACHABLE:
                continue
            for move in range(1, 5):
                nxt = nb[cell, move]
                if nxt < 0 or board[nxt] == RIGID:
                    continue
                nd = d + (WOOD_COST if board[nxt] == WOOD else 1)
                if nd < dist[nxt]:
                    dist[nxt] = nd
                    changed = True
        forward = not forward
    best = UNREACHABLE
    for k in range(ntargets):
        if dist[targets[k]] < best:
            best = dist[targets[k]]
    return best


@njit(cache=True, nogil=True)
def progress_value(root_cost, leaf_cost, n, weight):
    """The distance part of a leaf's value (module docstring), uncut; 0 when either end has
    no enemy in reach."""
    if root_cost >= UNREACHABLE or leaf_cost >= UNREACHABLE:
        return 0.0
    return weight * (root_cost - leaf_cost) / (2.0 * n)


@njit(cache=True, nogil=True)
def progress_of(board, nb, n, cell, start_cells, alive_end, root_alive, root_costs, weight,
                targets, dist):
    """The value of a rollout left undecided on an ``n`` x ``n`` board: ``board`` is where
    it ended (cell codes; ``nb`` its neighbour table, `enemy_cost`), ``cell`` our agent's
    cell where it began; per enemy ``k``, ``start_cells[k]`` its cell
    where the rollout began (-1: dead by then), ``alive_end[k]`` whether it lives at the end,
    ``root_alive[k]`` and ``root_costs[k]`` whether it lived at the search's root and our cost
    to it there (`root_costs`). ``targets`` (one per enemy) and ``dist`` (``n*n``) are
    scratch. Module docstring for the value."""
    count = 0
    root_cost = UNREACHABLE
    kills = 0
    for k in range(len(start_cells)):
        if root_alive[k] and not alive_end[k]:
            kills += 1
        if start_cells[k] >= 0 and alive_end[k]:
            targets[count] = start_cells[k]
            count += 1
            if root_costs[k] < root_cost:
                root_cost = root_costs[k]
    value = weight * kills
    if count > 0:
        value += progress_value(root_cost, enemy_cost(board, nb, cell, targets, count, dist),
                                n, weight)
    if value > weight:
        return weight
    if value < -weight:
        return -weight
    return value


def enemies_of(state: State, agent_id: int) -> np.ndarray:
    """The ids of ``agent_id``'s enemies (every agent outside its team), as int64."""
    team = state.config.team_of(agent_id)
    return np.array([a.id for a in state.agents if a.id not in team], dtype=np.int64)


def _board(state: State) -> np.ndarray:
    return np.frombuffer(state.board, dtype=np.uint8)


def root_costs(root: State, agent_id: int, enemies: np.ndarray,
               dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per enemy: whether it lives at the search's root, and our cheapest path cost to it
    there (`UNREACHABLE` if dead or walled off). Computed once per search."""
    alive = np.array([root.agents[e].alive for e in enemies], dtype=np.int64)
    costs = np.full(len(enemies), UNREACHABLE, dtype=np.int64)
    board, nb = _board(root), layout(root.config).neighbors
    target = np.zeros(1, dtype=np.int64)
    me = root.agents[agent_id]
    for k, e in enumerate(enemies):
        if alive[k] and me.alive:
            target[0] = root.agents[e].position
            costs[k] = enemy_cost(board, nb, me.position, target, 1, dist)
    return alive, costs


def state_progress(end: State, start: State, agent_id: int, enemies: np.ndarray,
                   root: tuple[np.ndarray, np.ndarray], weight: float,
                   dist: np.ndarray) -> float:
    """`progress_of` of a rollout from ``start`` left undecided at ``end`` (the Python
    engine's leaves), ``root`` from `root_costs`."""
    start_cells = np.array([start.agents[e].position if start.agents[e].alive else -1
                            for e in enemies], dtype=np.int64)
    alive_end = np.array([end.agents[e].alive for e in enemies], dtype=np.int64)
    targets = np.zeros(len(enemies), dtype=np.int64)
    return float(progress_of(_board(end), layout(end.config).neighbors,
                             end.config.board_size, start.agents[agent_id].position,
                             start_cells, alive_end, root[0], root[1], weight, targets, dist))


__all__ = ["UNREACHABLE", "WOOD_COST", "enemies_of", "enemy_cost", "progress_of",
           "progress_value", "root_costs", "state_progress"]
