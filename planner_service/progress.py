"""A progress value for rollouts that reach the depth limit with nothing decided.

Against an opponent that waits (Static), or from a start far from it (mini's main
diagonal: wood all the way), no affordable rollout reaches an outcome, so every root action
is worth 0 and the search's choice is its tie rule or rollout noise. The progress value
(`MCTSConfig.progress`, a named variant, not in the paper) scores such a leaf by how much
nearer the nearest living enemy it is than the root was, in the cost of a path that may run
through wood:

* a rigid wall cannot be crossed;
* a wooden box costs `WOOD_COST` steps (a bomb must clear it: lay, step away, wait);
* every other cell, one step (bombs and flames pass in a few steps).

The leaf's value is ``weight * (cost at the root - cost at the leaf) / (2 n)``, cut to
``[-weight, weight]``: moving one cell nearer on an 8 x 8 board is worth ``weight / 16``,
against an outcome's 1. The leaf's cost is measured from where the agents stood when the
rollout began (the tree's node: the moves the search chose) over the board the rollout
left (the wood its bombs cleared): the rollout's own random steps would otherwise add a
random walk of several cells to every value, as large as the one cell a move gains
(measured: with the rollout's end positions, replans at a main-diagonal start chose a move
nearer the enemy 2 times in 5). A hand-made stand-in for a learned critic (`MCTSConfig.leaf_value`)
that costs a few microseconds, so it runs inside the compiled search. Both engines call the
same function, so they value a leaf alike.
"""
from __future__ import annotations

import numpy as np

from env.compiled.kernel import njit
from env.constants import RIGID, WOOD
from env.state import State

CACHE_DEPENDS = ("env/constants.py", "env/compiled/kernel.py")
"""Reads the game's cell codes (numba folds them in): `env.compiled.jit_cache`."""
WOOD_COST = 3
"""Steps a wooden box on the path costs: it must be bombed before it can be crossed."""
UNREACHABLE = 1 << 30
"""The cost when no living enemy can be reached (walled off, or none left)."""


@njit(cache=True, nogil=True)
def enemy_cost(board, n, start, targets, ntargets, dist):
    """The cheapest path cost from cell ``start`` to the nearest of ``targets[:ntargets]``
    (cells), over ``board`` (cell codes, length ``n*n``): rigid walls closed, wood
    `WOOD_COST`, every other cell 1. ``dist`` is scratch of ``n*n`` ints. Sweeps of
    relaxation until nothing changes (Bellman-Ford; at most a few sweeps on boards this
    small). `UNREACHABLE` when no target can be reached."""
    cells = n * n
    for k in range(cells):
        dist[k] = UNREACHABLE
    dist[start] = 0
    changed = True
    while changed:
        changed = False
        for cell in range(cells):
            d = dist[cell]
            if d == UNREACHABLE:
                continue
            r = cell // n
            c = cell - r * n
            for move in range(4):
                if move == 0:
                    if r == 0:
                        continue
                    nxt = cell - n
                elif move == 1:
                    if r == n - 1:
                        continue
                    nxt = cell + n
                elif move == 2:
                    if c == 0:
                        continue
                    nxt = cell - 1
                else:
                    if c == n - 1:
                        continue
                    nxt = cell + 1
                code = board[nxt]
                if code == RIGID:
                    continue
                nd = d + (WOOD_COST if code == WOOD else 1)
                if nd < dist[nxt]:
                    dist[nxt] = nd
                    changed = True
    best = UNREACHABLE
    for k in range(ntargets):
        if dist[targets[k]] < best:
            best = dist[targets[k]]
    return best


@njit(cache=True, nogil=True)
def progress_value(root_cost, leaf_cost, n, weight):
    """The leaf's value from the two costs (module docstring); 0 when either end has no
    enemy in reach."""
    if root_cost >= UNREACHABLE or leaf_cost >= UNREACHABLE:
        return 0.0
    value = weight * (root_cost - leaf_cost) / (2.0 * n)
    if value > weight:
        return weight
    if value < -weight:
        return -weight
    return value


def enemies_of(state: State, agent_id: int) -> np.ndarray:
    """The ids of ``agent_id``'s enemies (every agent outside its team), as int64."""
    team = next(t for t in state.config.teams if agent_id in t)
    return np.array([a.id for a in state.agents if a.id not in team], dtype=np.int64)


def state_cost(state: State, agent_id: int, enemies: np.ndarray, dist: np.ndarray,
               positions: State | None = None) -> int:
    """`enemy_cost` over ``state``'s board, from where the agents stand in ``positions``
    (default: ``state`` itself; a search passes the state its rollout started from)."""
    at = state if positions is None else positions
    targets = np.array([at.agents[e].position for e in enemies if at.agents[e].alive],
                       dtype=np.int64)
    if not at.agents[agent_id].alive or len(targets) == 0:
        return UNREACHABLE
    board = np.frombuffer(state.board, dtype=np.uint8)
    return int(enemy_cost(board, state.config.board_size, at.agents[agent_id].position,
                          targets, len(targets), dist))


__all__ = ["UNREACHABLE", "WOOD_COST", "enemies_of", "enemy_cost", "progress_value",
           "state_cost"]
