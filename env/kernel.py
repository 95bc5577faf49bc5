"""A compiled twin of `env.rules.step` over a packed state, for search-heavy callers.

`env.rules.step` is the readable reference: immutable `State` values, one phase per
function. A tree search steps the game millions of times per training hour, and in CPython
even a step that does no rule work costs microseconds (building the new tuples alone). This
module runs the same phases, in the same order and with the same conflict resolution, over a
flat ``int32`` vector that is edited in place, compiled by numba. `tests/test_kernel.py`
runs the whole rule suite and thousands of random games through both and requires identical
states, rewards, done flags and death attributions.

The packed layout (offsets from `Layout`):

* header: ``step_count, num_bombs, num_flames, num_items``
* board: ``n*n`` cell codes
* agents: ``A`` rows of ``position, alive, ammo, blast_strength, can_kick``
* bombs: ``max_bombs`` rows of ``position, life, blast_strength, moving_direction, owner``
* flames: ``max_flames`` rows of ``position, life``
* items: ``max_items`` rows of ``cell, code``

List order (bombs, flames, items) is kept exactly as `State` keeps it, because bomb order
decides conflicts and flame order decides which of two flames on a cell reveals its item.

Without numba installed, or with ``NUMBA_DISABLE_JIT=1``, the same functions run as plain
Python (slowly); results do not depend on it.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np

from .config import GameConfig
from .constants import MAX_AMMO, GameType
from .state import AgentState, Bomb, Flame, State

try:  # numba is a dependency; the fallback keeps a broken install usable, only slower.
    from numba import njit
except ImportError:  # pragma: no cover - exercised only without numba
    def njit(*args, **kwargs):
        if len(args) == 1 and callable(args[0]) and not kwargs:
            return args[0]
        return lambda f: f

# Cell codes and actions, as plain module constants numba folds in.
_PASSAGE, _RIGID, _WOOD, _BOMB, _FLAMES = 0, 1, 2, 3, 4
_EXTRA_BOMB, _INCR_RANGE, _KICK, _AGENT0 = 6, 7, 8, 10
_LAY_BOMB = 5
_NEW_BOMB_LIFE = 10
_NEW_FLAME_LIFE = 2
_MAX_AMMO = MAX_AMMO
_FFA, _TEAM = int(GameType.FFA), int(GameType.Team)

# Header fields.
H_STEP, H_BOMBS, H_FLAMES, H_ITEMS = 0, 1, 2, 3
HEADER = 4
AGENT_FIELDS, BOMB_FIELDS, FLAME_FIELDS, ITEM_FIELDS = 5, 5, 2, 2

# `cfg` vector fields (game constants the step needs).
C_N, C_AGENTS, C_TYPE, C_MAX_STEPS, C_BLAST_CAP = 0, 1, 2, 3, 4
C_BOARD, C_AGENT, C_BOMB, C_FLAME, C_ITEM = 5, 6, 7, 8, 9
C_MAX_BOMBS, C_MAX_FLAMES, C_MAX_ITEMS, C_SIZE = 10, 11, 12, 13
CFG_LEN = 14


class KernelCapacityError(ValueError):
    """A state with more bombs, flames or items than the packed layout holds."""


@dataclass(frozen=True)
class Layout:
    """Where each part of a packed state lives, for one game config."""

    config: GameConfig
    cfg: np.ndarray
    """The int64 vector of constants every kernel function takes."""
    neighbors: np.ndarray
    """``int32[n*n, 5]``: the cell one move away per action (column 0 is the cell), or -1."""

    @property
    def size(self) -> int:
        return int(self.cfg[C_SIZE])


@lru_cache(maxsize=None)
def layout(config: GameConfig) -> Layout:
    """The packed layout of ``config`` (cached: configs are frozen).

    Capacities are the most a game can hold: bombs lie on distinct cells (no bomb is laid,
    moved or kicked onto another), a step adds at most one flame per cell and a flame lives
    through lives 2, 1 and 0 (so three generations of at most ``n*n``), and items lie under
    distinct cells. `pack` refuses states outside these bounds, which is what keeps the
    in-place kernel inside its arrays."""
    n, a = config.board_size, config.num_agents
    cells = n * n
    max_bombs, max_flames, max_items = cells, 3 * cells, cells
    board = HEADER
    agent = board + cells
    bomb = agent + AGENT_FIELDS * a
    flame = bomb + BOMB_FIELDS * max_bombs
    item = flame + FLAME_FIELDS * max_flames
    size = item + ITEM_FIELDS * max_items
    cfg = np.array([n, a, int(config.game_type), config.max_steps, config.blast_cap,
                    board, agent, bomb, flame, item, max_bombs, max_flames, max_items, size],
                   dtype=np.int64)
    nb = np.full((cells, 5), -1, dtype=np.int32)
    for cell in range(cells):
        r, c = divmod(cell, n)
        nb[cell] = (cell, cell - n if r > 0 else -1, cell + n if r < n - 1 else -1,
                    cell - 1 if c > 0 else -1, cell + 1 if c < n - 1 else -1)
    cfg.setflags(write=False)
    nb.setflags(write=False)
    return Layout(config, cfg, nb)


# ----------------------------------------------------------------------------------------
# Packing (Python side; not on the hot path)


def pack(state: State, out: np.ndarray | None = None) -> np.ndarray:
    """The packed ``int32`` vector of ``state`` (into ``out`` when given)."""
    lay = layout(state.config)
    cfg = lay.cfg
    _check_capacity(state)
    s = np.zeros(lay.size, dtype=np.int32) if out is None else out
    s[H_STEP] = state.step_count
    s[H_BOMBS], s[H_FLAMES], s[H_ITEMS] = len(state.bombs), len(state.flames), len(state.items)
    b0 = cfg[C_BOARD]
    s[b0:b0 + len(state.board)] = np.frombuffer(state.board, dtype=np.uint8)
    a0 = cfg[C_AGENT]
    for k, ag in enumerate(state.agents):
        s[a0 + AGENT_FIELDS * k:a0 + AGENT_FIELDS * (k + 1)] = (
            ag.position, ag.alive, ag.ammo, ag.blast_strength, ag.can_kick)
    if state.bombs:
        o = cfg[C_BOMB]
        s[o:o + BOMB_FIELDS * len(state.bombs)] = np.array(state.bombs, dtype=np.int32).ravel()
    if state.flames:
        o = cfg[C_FLAME]
        s[o:o + FLAME_FIELDS * len(state.flames)] = np.array(state.flames,
                                                             dtype=np.int32).ravel()
    if state.items:
        o = cfg[C_ITEM]
        s[o:o + ITEM_FIELDS * len(state.items)] = np.array(state.items, dtype=np.int32).ravel()
    return s


def _check_capacity(state: State) -> None:
    cells = state.config.board_size ** 2
    bomb_cells = [b.position for b in state.bombs]
    if len(set(bomb_cells)) != len(bomb_cells):
        raise KernelCapacityError("two bombs share a cell; the packed kernel needs bombs on "
                                  "distinct cells (as every real game has them)")
    lives = [f.life for f in state.flames]
    if any(not 0 <= life <= 2 for life in lives):
        raise KernelCapacityError(f"flame lives must be 0..2 for the kernel, got {lives}")
    if any(lives.count(life) > cells for life in (0, 1, 2)):
        raise KernelCapacityError(f"more than {cells} flames of one life")
    item_cells = [cell for cell, _ in state.items]
    if len(set(item_cells)) != len(item_cells):
        raise KernelCapacityError("two hidden items share a cell")


def unpack(s: np.ndarray, config: GameConfig) -> State:
    """The `State` a packed vector describes."""
    cfg = layout(config).cfg
    n2 = config.board_size ** 2
    b0, a0 = int(cfg[C_BOARD]), int(cfg[C_AGENT])
    board = s[b0:b0 + n2].astype(np.uint8).tobytes()
    agents = tuple(
        AgentState(k, int(row[0]), bool(row[1]), int(row[2]), int(row[3]), bool(row[4]))
        for k, row in enumerate(s[a0:a0 + AGENT_FIELDS * config.num_agents]
                                .reshape(-1, AGENT_FIELDS).tolist()))
    o = int(cfg[C_BOMB])
    bombs = tuple(Bomb(*row) for row in
                  s[o:o + BOMB_FIELDS * int(s[H_BOMBS])].reshape(-1, BOMB_FIELDS).tolist())
    o = int(cfg[C_FLAME])
    flames = tuple(Flame(*row) for row in
                   s[o:o + FLAME_FIELDS * int(s[H_FLAMES])].reshape(-1, FLAME_FIELDS).tolist())
    o = int(cfg[C_ITEM])
    items = tuple(tuple(row) for row in
                  s[o:o + ITEM_FIELDS * int(s[H_ITEMS])].reshape(-1, ITEM_FIELDS).tolist())
    return State(config, int(s[H_STEP]), board, agents, bombs, flames, items)


class Workspace:
    """Scratch arrays one step needs, allocated once per caller (the kernel allocates
    nothing per step). ``deaths[i]`` after a step: -1 if agent i did not die in it, else the
    bit mask of the owners whose blasts covered its cell (0: it died in older flames)."""

    __slots__ = ("ints", "cells", "rewards", "deaths")

    def __init__(self, config: GameConfig) -> None:
        lay = layout(config)
        a, cells = config.num_agents, config.board_size ** 2
        max_bombs = int(lay.cfg[C_MAX_BOMBS])
        self.ints = np.zeros(8 * a + 6 * max_bombs + 4 * (a + max_bombs) + 2 * (a + max_bombs),
                             dtype=np.int64)
        self.cells = np.zeros(4 * cells, dtype=np.int64)
        self.rewards = np.zeros(a, dtype=np.int64)
        self.deaths = np.full(a, -1, dtype=np.int64)


# ----------------------------------------------------------------------------------------
# The compiled step


@njit(cache=True, nogil=True)
def _stops_bomb(code):
    """Whether a moving or kicked bomb cannot enter a cell holding ``code``: walls and
    power-ups (`env.rules._BOMB_BLOCKERS`)."""
    return (code == _RIGID or code == _WOOD or code == _EXTRA_BOMB or code == _INCR_RANGE
            or code == _KICK)


@njit(cache=True, nogil=True)
def step_inplace(cfg, nb, s, actions, ints, cells, rewards, deaths):  # noqa: C901
    """Advance packed state ``s`` by one step under ``actions`` (one per agent; dead agents'
    ignored), in place. Fills ``rewards`` and ``deaths``; returns whether the game is done.
    Actions must be in 0..5 (callers validate; the planner only draws legal codes)."""
    n2 = cfg[C_N] * cfg[C_N]
    num_agents = cfg[C_AGENTS]
    B0, A0, BB0, F0, I0 = cfg[C_BOARD], cfg[C_AGENT], cfg[C_BOMB], cfg[C_FLAME], cfg[C_ITEM]

    # Scratch views (see Workspace for the sizes).
    max_bombs = cfg[C_MAX_BOMBS]
    o = 0
    alive_ids = ints[o:o + num_agents]; o += num_agents
    acts = ints[o:o + num_agents]; o += num_agents
    a_cur = ints[o:o + num_agents]; o += num_agents
    a_des = ints[o:o + num_agents]; o += num_agents
    kicker_of = ints[o:o + num_agents]; o += num_agents
    late_a = ints[o:o + 2 * num_agents]; o += 2 * num_agents
    o += num_agents
    b_cur = ints[o:o + max_bombs]; o += max_bombs
    b_des = ints[o:o + max_bombs]; o += max_bombs
    kicked_by = ints[o:o + max_bombs]; o += max_bombs
    late_b = ints[o:o + 2 * max_bombs]; o += 2 * max_bombs
    o += max_bombs
    crossings = ints[o:o + 4 * (num_agents + max_bombs)]
    a_occ = cells[0:n2]
    b_occ = cells[n2:2 * n2]
    flamed = cells[2 * n2:3 * n2]
    owners = cells[3 * n2:4 * n2]

    # 1. Flames age: life-0 flames die (revealing their hidden item or leaving Passage), the
    # rest lose a life and are drawn again; survivors keep their order.
    nf = s[H_FLAMES]
    ni = s[H_ITEMS]
    kept = 0
    for f in range(nf):
        pos = s[F0 + 2 * f]
        life = s[F0 + 2 * f + 1]
        if life != 0:
            s[F0 + 2 * kept] = pos
            s[F0 + 2 * kept + 1] = life - 1
            kept += 1
            continue
        code = _PASSAGE
        for k in range(ni):
            if s[I0 + 2 * k] == pos:
                code = s[I0 + 2 * k + 1]
                for m in range(k, ni - 1):
                    s[I0 + 2 * m] = s[I0 + 2 * m + 2]
                    s[I0 + 2 * m + 1] = s[I0 + 2 * m + 3]
                ni -= 1
                break
        s[B0 + pos] = code
    nf = kept
    for f in range(nf):
        s[B0 + s[F0 + 2 * f]] = _FLAMES

    # 2. Agent intents, in id order.
    nalive = 0
    for i in range(num_agents):
        if s[A0 + 5 * i + 1]:
            alive_ids[nalive] = i
            nalive += 1
    nbombs = s[H_BOMBS]
    for k in range(nalive):
        i = alive_ids[k]
        pos = s[A0 + 5 * i]
        act = actions[i]
        acts[k] = act
        a_cur[k] = pos
        a_des[k] = pos
        s[B0 + pos] = _PASSAGE
        if act == _LAY_BOMB:
            if s[A0 + 5 * i + 2] > 0:
                free = True
                for j in range(nbombs):
                    if s[BB0 + 5 * j] == pos:
                        free = False
                        break
                if free:
                    s[A0 + 5 * i + 2] -= 1
                    o = BB0 + 5 * nbombs
                    s[o] = pos
                    s[o + 1] = _NEW_BOMB_LIFE
                    s[o + 2] = s[A0 + 5 * i + 3]
                    s[o + 3] = 0
                    s[o + 4] = i
                    nbombs += 1
        elif act != 0:
            target = nb[pos, act]
            if target >= 0:
                code = s[B0 + target]
                if code != _RIGID and code != _WOOD:
                    a_des[k] = target

    # 3. Bomb intents, in list order.
    bombs_move = False
    for j in range(nbombs):
        pos = s[BB0 + 5 * j]
        b_cur[j] = pos
        b_des[j] = pos
        kicked_by[j] = -1
        s[B0 + pos] = _PASSAGE
        direction = s[BB0 + 5 * j + 3]
        if direction != 0:
            target = nb[pos, direction]
            if target >= 0 and not _stops_bomb(s[B0 + target]):
                b_des[j] = target
                bombs_move = True

    # 4.-7. Conflicts, only when some could exist (most steps have none).
    conflict = bombs_move
    if not conflict:
        for k in range(nalive):
            d = a_des[k]
            if d == a_cur[k]:
                continue
            for m in range(nalive):
                if a_cur[m] == d:
                    conflict = True
            for j in range(nbombs):
                if b_cur[j] == d:
                    conflict = True
            for m in range(k):
                if a_des[m] != a_cur[m] and a_des[m] == d:
                    conflict = True
            if conflict:
                break
    if conflict:
        _resolve(nb, s, B0, nalive, acts, a_cur, a_des, alive_ids, A0, nbombs, b_cur, b_des,
                 kicked_by, kicker_of, late_a, late_b, crossings, a_occ, b_occ, n2, BB0)

    for j in range(nbombs):
        if b_des[j] == b_cur[j] and kicked_by[j] < 0:
            s[BB0 + 5 * j + 3] = 0
        else:
            s[BB0 + 5 * j] = b_des[j]
    for k in range(nalive):
        dest = a_des[k]
        if dest != a_cur[k]:
            i = alive_ids[k]
            s[A0 + 5 * i] = dest
            code = s[B0 + dest]
            if code == _EXTRA_BOMB:
                s[A0 + 5 * i + 2] = min(s[A0 + 5 * i + 2] + 1, _MAX_AMMO)
            elif code == _INCR_RANGE:
                s[A0 + 5 * i + 3] = min(s[A0 + 5 * i + 3] + 1, cfg[C_BLAST_CAP])
            elif code == _KICK:
                s[A0 + 5 * i + 4] = 1

    # 9.-10. Bomb timers and chain explosions. Rays read the board as it is before any of
    # this step's explosions.
    any_blast = False
    if nbombs > 0:
        exploding = False
        for j in range(nbombs):
            o = BB0 + 5 * j
            s[o + 1] -= 1
            if s[o + 1] == 0:
                exploding = True
            elif s[B0 + s[o]] == _FLAMES:
                s[o + 1] = 0
                exploding = True
        if exploding:
            for c in range(n2):
                flamed[c] = 0
                owners[c] = 0
        while exploding:
            exploding = False
            remaining = 0
            for j in range(nbombs):
                o = BB0 + 5 * j
                if s[o + 1] != 0:
                    if remaining != j:
                        for f in range(5):
                            s[BB0 + 5 * remaining + f] = s[o + f]
                    remaining += 1
                    continue
                owner = s[o + 4]
                s[A0 + 5 * owner + 2] = min(s[A0 + 5 * owner + 2] + 1, _MAX_AMMO)
                origin = s[o]
                bit = 1 << owner
                flamed[origin] = 1
                owners[origin] |= bit
                reach = s[o + 2] - 1
                for direction in range(1, 5):
                    cell = origin
                    for _ in range(reach):
                        cell = nb[cell, direction]
                        if cell < 0:
                            break
                        code = s[B0 + cell]
                        if code == _RIGID:
                            break
                        flamed[cell] = 1
                        owners[cell] |= bit
                        if code == _WOOD:
                            break
                any_blast = True
            nbombs = remaining
            for j in range(nbombs):
                o = BB0 + 5 * j
                if flamed[s[o]]:
                    s[o + 1] = 0
                    exploding = True
        for j in range(nbombs):
            s[B0 + s[BB0 + 5 * j]] = _BOMB
        if any_blast:
            for c in range(n2):
                if flamed[c]:
                    s[F0 + 2 * nf] = c
                    s[F0 + 2 * nf + 1] = _NEW_FLAME_LIFE
                    nf += 1
    for f in range(nf):
        s[B0 + s[F0 + 2 * f]] = _FLAMES

    # Deaths: an agent on a flamed cell dies; the others are drawn on the board.
    for i in range(num_agents):
        deaths[i] = -1
    for k in range(nalive):
        i = alive_ids[k]
        p = s[A0 + 5 * i]
        if s[B0 + p] == _FLAMES:
            s[A0 + 5 * i + 1] = 0
            deaths[i] = owners[p] if any_blast else 0
        else:
            s[B0 + p] = _AGENT0 + i

    s[H_STEP] += 1
    s[H_BOMBS] = nbombs
    s[H_FLAMES] = nf
    s[H_ITEMS] = ni
    return outcome_inplace(cfg, s, rewards)


@njit(cache=True, nogil=True)
def _crossing(crossings, ncross, cur, des, index, is_agent):
    """The entry of the border between ``cur`` and ``des`` among the first ``ncross``
    crossings, or -1 after recording this mover there as entry ``ncross`` (the caller then
    counts it). Entries are rows of (lo, hi, index, is_agent)."""
    lo, hi = min(cur, des), max(cur, des)
    for e in range(ncross):
        if crossings[4 * e] == lo and crossings[4 * e + 1] == hi:
            return e
    crossings[4 * ncross] = lo
    crossings[4 * ncross + 1] = hi
    crossings[4 * ncross + 2] = index
    crossings[4 * ncross + 3] = is_agent
    return -1


@njit(cache=True, nogil=True)
def _bounce(des, cur, count, own_occ, other_occ):
    """One pass of phase 5 over agents or bombs: a mover whose target more than one of its
    kind or of the other kind wants stays, adding to its own cell's count. Returns whether
    any mover stayed."""
    changed = False
    for k in range(count):
        d, c = des[k], cur[k]
        if d != c and (own_occ[d] > 1 or other_occ[d] > 1):
            des[k] = c
            own_occ[c] += 1
            changed = True
    return changed


@njit(cache=True, nogil=True)
def _resolve(nb, s, B0, nalive, acts, a_cur, a_des, alive_ids, A0, nbombs, b_cur, b_des,
             kicked_by, kicker_of, late_a, late_b, crossings, a_occ, b_occ, n2, BB0):
    """Phases 4-7 of `env.rules._resolve_moves`, over index arrays instead of dicts."""
    # 4. Swaps, keyed by the border between two cells (lo, hi); entries stay once added.
    ncross = 0
    for k in range(nalive):
        kicker_of[k] = -1
        if a_des[k] != a_cur[k]:
            other = _crossing(crossings, ncross, a_cur[k], a_des[k], k, 1)
            if other >= 0:
                a_des[k] = a_cur[k]
                m = crossings[4 * other + 2]
                a_des[m] = a_cur[m]
            else:
                ncross += 1
    for j in range(nbombs):
        if b_des[j] != b_cur[j]:
            other = _crossing(crossings, ncross, b_cur[j], b_des[j], j, 0)
            if other >= 0:
                b_des[j] = b_cur[j]
                if crossings[4 * other + 3] == 0:
                    m = crossings[4 * other + 2]
                    b_des[m] = b_cur[m]
            else:
                ncross += 1

    # 5. Same-target collisions until nothing changes (a stay adds to its cell's count).
    for c in range(n2):
        a_occ[c] = 0
        b_occ[c] = 0
    for k in range(nalive):
        a_occ[a_des[k]] += 1
    for j in range(nbombs):
        b_occ[b_des[j]] += 1
    change = True
    while change:
        agents_bounced = _bounce(a_des, a_cur, nalive, a_occ, b_occ)
        bombs_bounced = _bounce(b_des, b_cur, nbombs, b_occ, a_occ)
        change = agents_bounced or bombs_bounced
    if nbombs == 0:
        return

    # 6. Kicks: each bomb whose wanted cell an agent also wants.
    nlb = 0
    nla = 0
    for j in range(nbombs):
        d = b_des[j]
        if a_occ[d] == 0:
            continue
        k = -1
        for m in range(nalive):
            if a_des[m] == d:
                k = m
                break
        if k < 0:
            continue
        if d == a_cur[k]:
            if d != b_cur[j]:
                late_b[2 * nlb] = j
                late_b[2 * nlb + 1] = b_cur[j]
                nlb += 1
            continue
        # A kick needs the ability and a free target beyond the bomb; otherwise the agent
        # and the bomb both go back.
        direction = acts[k]
        target = nb[d, direction]
        ok = (s[A0 + 5 * alive_ids[k] + 4] != 0 and target >= 0 and a_occ[target] == 0
              and b_occ[target] == 0 and not _stops_bomb(s[B0 + target]))
        if ok:
            b_occ[d] = 0
            late_b[2 * nlb] = j
            late_b[2 * nlb + 1] = target
            nlb += 1
            kicked_by[j] = k
            kicker_of[k] = j
            s[BB0 + 5 * j + 3] = direction
        else:
            late_b[2 * nlb] = j
            late_b[2 * nlb + 1] = b_cur[j]
            nlb += 1
            late_a[2 * nla] = k
            late_a[2 * nla + 1] = a_cur[k]
            nla += 1
    for e in range(nlb):
        j, p = late_b[2 * e], late_b[2 * e + 1]
        b_des[j] = p
        b_occ[p] += 1
    for e in range(nla):
        k, p = late_a[2 * e], late_a[2 * e + 1]
        a_des[k] = p
        a_occ[p] += 1

    # 7. Late conflicts: an agent and a bomb share a cell only if neither moved; undoing a
    # kick sends the other party back too.
    change = nlb > 0 or nla > 0
    while change:
        change = False
        for k in range(nalive):
            d, c = a_des[k], a_cur[k]
            if d != c and (a_occ[d] > 1 or b_occ[d] != 0):
                j = kicker_of[k]
                if j >= 0:
                    kicker_of[k] = -1
                    b_des[j] = b_cur[j]
                    b_occ[b_cur[j]] += 1
                    kicked_by[j] = -1
                a_des[k] = c
                a_occ[c] += 1
                change = True
        for j in range(nbombs):
            d, c = b_des[j], b_cur[j]
            if d == c and kicked_by[j] < 0:
                continue
            if b_occ[d] > 1 or a_occ[d] != 0:
                b_des[j] = c
                b_occ[c] += 1
                k = kicked_by[j]
                if k >= 0:
                    kicked_by[j] = -1
                    a_des[k] = a_cur[k]
                    a_occ[a_cur[k]] += 1
                    kicker_of[k] = -1
                change = True


@njit(cache=True, nogil=True)
def outcome_inplace(cfg, s, rewards):
    """`env.rules.outcome` (no training agent): fills ``rewards``, returns done."""
    num_agents = cfg[C_AGENTS]
    A0 = cfg[C_AGENT]
    nalive = 0
    last = -1
    for i in range(num_agents):
        if s[A0 + 5 * i + 1]:
            nalive += 1
            last = i
    over_time = s[H_STEP] >= cfg[C_MAX_STEPS]
    if cfg[C_TYPE] == _TEAM:
        # Teams (0, 2) and (1, 3): a team wins when every living agent belongs to it.
        alive0 = s[A0 + 1] != 0 or s[A0 + 5 * 2 + 1] != 0
        alive1 = s[A0 + 5 + 1] != 0 or s[A0 + 5 * 3 + 1] != 0
        exact0 = s[A0 + 1] != 0 and s[A0 + 5 * 2 + 1] != 0 and not alive1
        exact1 = s[A0 + 5 + 1] != 0 and s[A0 + 5 * 3 + 1] != 0 and not alive0
        done = over_time or nalive <= 1 or exact0 or exact1
        winner = -1
        if nalive > 0:
            if not alive1:
                winner = 0
            elif not alive0:
                winner = 1
        for i in range(num_agents):
            if winner >= 0:
                rewards[i] = 1 if i % 2 == winner else -1
            elif over_time or nalive == 0:
                rewards[i] = -1
            else:
                rewards[i] = 0
        return done
    if nalive > 1 and not over_time:
        for i in range(num_agents):
            if cfg[C_TYPE] == _FFA and not s[A0 + 5 * i + 1]:
                rewards[i] = -1
            else:
                rewards[i] = 0
        return False
    for i in range(num_agents):
        if nalive == 1:
            rewards[i] = 1 if i == last else -1
        elif over_time:
            rewards[i] = -1
        elif cfg[C_TYPE] == _FFA and not s[A0 + 5 * i + 1]:
            rewards[i] = -1
        else:
            rewards[i] = 0
    return True


# ----------------------------------------------------------------------------------------
# A `step`-shaped wrapper, for tests and for callers that want the twin on `State` values


class KernelStepper:
    """``stepper(state, actions)`` gives the same `StepResult` as `env.rules.step`, computed
    by the compiled kernel (info's result and winners come from `env.rules.outcome`)."""

    def __init__(self, config: GameConfig) -> None:
        self.config = config
        self.layout = layout(config)
        self.ws = Workspace(config)
        self._acts = np.zeros(config.num_agents, dtype=np.int64)

    def __call__(self, state: State, actions: Sequence[int]):
        from .rules import StepResult, outcome

        if state.config != self.config:
            raise ValueError(f"this stepper is for {self.config.name}, not {state.config.name}")
        if len(actions) != len(state.agents):
            raise ValueError(f"expected {len(state.agents)} actions, got {len(actions)}")
        for a in state.agents:
            if a.alive and not 0 <= actions[a.id] <= 5:
                raise ValueError(f"agent {a.id}: action {actions[a.id]!r} is not in 0..5")
        self._acts[:] = [int(x) for x in actions]
        s = pack(state)
        ws = self.ws
        done = step_inplace(self.layout.cfg, self.layout.neighbors, s, self._acts, ws.ints,
                            ws.cells, ws.rewards, ws.deaths)
        new_state = unpack(s, state.config)
        ref_done, rewards, info = outcome(new_state)
        if bool(done) != ref_done or list(ws.rewards) != rewards:
            raise AssertionError(f"kernel outcome ({done}, {list(ws.rewards)}) differs from "
                                 f"env.rules.outcome ({ref_done}, {rewards})")
        deaths = {i: [o for o in range(state.config.num_agents) if int(m) >> o & 1]
                  for i, m in enumerate(ws.deaths) if m >= 0}
        if deaths:
            info["deaths"] = deaths
        return StepResult(new_state, rewards, ref_done, info)


def kernel_step(state: State, actions: Sequence[int]):
    """`env.rules.step` computed by the kernel (a cached `KernelStepper` per config)."""
    return _stepper(state.config)(state, actions)


@lru_cache(maxsize=None)
def _stepper(config: GameConfig) -> KernelStepper:
    return KernelStepper(config)


__all__ = ["KernelCapacityError", "KernelStepper", "Layout", "Workspace", "kernel_step",
           "layout", "outcome_inplace", "pack", "step_inplace", "unpack"]
