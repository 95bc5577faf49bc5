"""A compiled twin of `env.rules.step` over a packed state, for search-heavy callers.

`env.rules.step` is the readable reference: immutable `State` values, one phase per
function. A tree search steps the game millions of times per training hour, and in CPython
even a step that does no rule work costs microseconds (building the new tuples alone). This
module runs the same phases, in the same order and with the same conflict resolution, over a
flat ``int32`` vector that is edited in place, compiled by numba: one function per phase,
named as in `env.rules`. `tests/test_kernel.py` runs the whole rule suite and thousands of
random games through both and requires identical states, rewards, done flags and death
attributions.

The packed layout (section starts in the `Layout`'s ``cfg`` vector, ``C_BOARD`` ...;
fields within a record by the named offsets below):

* header: ``H_STEP, H_BOMBS, H_FLAMES, H_ITEMS`` (the step count and the list lengths)
* board: ``n*n`` cell codes, from ``cfg[C_BOARD]``
* agents: ``num_agents`` records of `AGENT_FIELDS` from ``cfg[C_AGENT]``:
  ``AGENT_POSITION, AGENT_ALIVE, AGENT_AMMO, AGENT_BLAST_STRENGTH, AGENT_CAN_KICK``
* bombs: ``max_bombs`` records of `BOMB_FIELDS` from ``cfg[C_BOMB]``:
  ``BOMB_POSITION, BOMB_LIFE, BOMB_BLAST_STRENGTH, BOMB_DIRECTION, BOMB_OWNER``
* flames: ``max_flames`` records of `FLAME_FIELDS` from ``cfg[C_FLAME]``:
  ``FLAME_POSITION, FLAME_LIFE, FLAME_OWNERS`` (the owner bit mask of `Flame.owners`)
* items: ``max_items`` records of `ITEM_FIELDS` from ``cfg[C_ITEM]``: ``ITEM_CELL, ITEM_CODE``

So agent ``i``'s ammo is ``s[cfg[C_AGENT] + AGENT_FIELDS * i + AGENT_AMMO]``. Positions are
flat cell indices, as in `State`. List order (bombs, flames, items) is kept exactly as
`State` keeps it, because bomb order decides conflicts and flame order decides which of two
flames on a cell reveals its item.

Cell codes and game constants come from `env.constants`: numba reads module-level integers
as compile-time constants. (Its on-disk cache is keyed on this file, so an edit to
`env.constants` alone needs ``__pycache__`` cleared; the codes are the reference's and do
not change.)

Without numba installed, or with ``NUMBA_DISABLE_JIT=1``, the same functions run as plain
Python (slowly); results do not depend on it.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np

from ..config import GameConfig
from ..constants import (AGENT0, BOMB, EXTRA_BOMB, FLAMES, INCR_RANGE, KICK, LAY_BOMB,
                        MAX_AMMO, NEW_BOMB_LIFE, NEW_FLAME_LIFE, PASSAGE, RIGID, STOP, WOOD,
                        GameType)
from ..state import AgentState, Bomb, Flame, State, owner_ids

CACHE_DEPENDS = ("env/constants.py",)
"""Files whose change must recompile this module (`env.compiled.jit_cache`): numba folds
the constants' integers in."""

try:  # numba is a dependency; the fallback keeps a broken install usable, only slower.
    from numba import njit
except ImportError:  # pragma: no cover - exercised only without numba
    def njit(*args, **kwargs):
        if len(args) == 1 and callable(args[0]) and not kwargs:
            return args[0]
        return lambda f: f

# Game types as plain ints (numba folds module-level ints, not enum members).
_FFA, _TEAM = int(GameType.FFA), int(GameType.Team)

# Header fields.
H_STEP, H_BOMBS, H_FLAMES, H_ITEMS = 0, 1, 2, 3
HEADER = 4
# Record fields, in the order of `AgentState` (less its id), `Bomb`, `Flame` and the
# ``(cell, code)`` item pairs.
AGENT_POSITION, AGENT_ALIVE, AGENT_AMMO, AGENT_BLAST_STRENGTH, AGENT_CAN_KICK = 0, 1, 2, 3, 4
AGENT_FIELDS = 5
BOMB_POSITION, BOMB_LIFE, BOMB_BLAST_STRENGTH, BOMB_DIRECTION, BOMB_OWNER = 0, 1, 2, 3, 4
BOMB_FIELDS = 5
FLAME_POSITION, FLAME_LIFE, FLAME_OWNERS = 0, 1, 2
FLAME_FIELDS = 3
ITEM_CELL, ITEM_CODE = 0, 1
ITEM_FIELDS = 2

# Columns of `Workspace.deaths` (the two death attributions of `env.rules.step`).
DEATH_BLAST, DEATH_FLAMES = 0, 1

# `cfg` vector fields (game constants the step needs, and where each section starts).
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

    def agent(self, i: int) -> int:
        """Offset of agent ``i``'s record (add ``AGENT_AMMO`` etc.)."""
        return int(self.cfg[C_AGENT]) + AGENT_FIELDS * i

    def bomb(self, j: int) -> int:
        """Offset of bomb ``j``'s record (add ``BOMB_LIFE`` etc.)."""
        return int(self.cfg[C_BOMB]) + BOMB_FIELDS * j

    def flame(self, f: int) -> int:
        """Offset of flame ``f``'s record (add ``FLAME_LIFE`` etc.)."""
        return int(self.cfg[C_FLAME]) + FLAME_FIELDS * f

    def item(self, k: int) -> int:
        """Offset of hidden item ``k``'s record (add ``ITEM_CODE`` etc.)."""
        return int(self.cfg[C_ITEM]) + ITEM_FIELDS * k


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


def _agent_record(ag: AgentState) -> tuple[int, ...]:
    record = [0] * AGENT_FIELDS
    record[AGENT_POSITION], record[AGENT_ALIVE], record[AGENT_AMMO] = (
        ag.position, ag.alive, ag.ammo)
    record[AGENT_BLAST_STRENGTH], record[AGENT_CAN_KICK] = ag.blast_strength, ag.can_kick
    return tuple(record)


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
    for k, ag in enumerate(state.agents):
        s[lay.agent(k):lay.agent(k + 1)] = _agent_record(ag)
    # `Bomb`, `Flame` and the item pairs are already in record order (tests/test_kernel.py).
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


def capacity_problems(state: State) -> list[str]:
    """Why ``state`` does not fit the packed layout (empty when it does). No state a game
    reaches is refused; decoders of outside input (the planner's wire) call this so that
    such a state is refused as bad input, not met as an error inside the kernel."""
    cells = state.config.board_size ** 2
    problems = []
    bomb_cells = [b.position for b in state.bombs]
    if len(set(bomb_cells)) != len(bomb_cells):
        problems.append("two bombs share a cell; the packed kernel needs bombs on distinct "
                        "cells (as every real game has them)")
    lives = [f.life for f in state.flames]
    if any(not 0 <= life <= 2 for life in lives):
        problems.append(f"flame lives must be 0..2 for the kernel, got {lives}")
    elif any(lives.count(life) > cells for life in (0, 1, 2)):
        problems.append(f"more than {cells} flames of one life")
    item_cells = [cell for cell, _ in state.items]
    if len(set(item_cells)) != len(item_cells):
        problems.append("two hidden items share a cell")
    return problems


def _check_capacity(state: State) -> None:
    problems = capacity_problems(state)
    if problems:
        raise KernelCapacityError(problems[0])


def unpack(s: np.ndarray, config: GameConfig) -> State:
    """The `State` a packed vector describes."""
    cfg = layout(config).cfg
    n2 = config.board_size ** 2
    b0, a0 = int(cfg[C_BOARD]), int(cfg[C_AGENT])
    board = s[b0:b0 + n2].astype(np.uint8).tobytes()
    agents = tuple(
        AgentState(k, int(row[AGENT_POSITION]), bool(row[AGENT_ALIVE]), int(row[AGENT_AMMO]),
                   int(row[AGENT_BLAST_STRENGTH]), bool(row[AGENT_CAN_KICK]))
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


def death_info(deaths: np.ndarray) -> dict:
    """The ``deaths`` and ``burned_by`` entries of `env.rules.step`'s info that a step's
    `Workspace.deaths` encodes (empty when nobody died)."""
    died = [i for i, m in enumerate(deaths[:, DEATH_BLAST].tolist()) if m >= 0]
    if not died:
        return {}
    return {"deaths": {i: owner_ids(int(deaths[i, DEATH_BLAST])) for i in died},
            "burned_by": {i: owner_ids(int(deaths[i, DEATH_FLAMES])) for i in died}}


class Workspace:
    """Scratch arrays one step needs, allocated once per caller (the kernel allocates
    nothing per step). ``deaths[i]`` after a step: -1 in both columns if agent i did not
    die in it, else ``deaths[i, DEATH_BLAST]`` is the owner bit mask of this step's blasts
    on its cell (0: it died in older flames; info's "deaths") and ``deaths[i, DEATH_FLAMES]``
    that of every flame on its cell (info's "burned_by")."""

    __slots__ = ("ints", "cells", "rewards", "deaths")

    def __init__(self, config: GameConfig) -> None:
        lay = layout(config)
        a, cells = config.num_agents, config.board_size ** 2
        max_bombs = int(lay.cfg[C_MAX_BOMBS])
        # 8 per agent and 6 per bomb (see step_inplace), then the crossings of phase 4.
        self.ints = np.zeros(8 * a + 6 * max_bombs + 4 * (a + max_bombs) + 2 * (a + max_bombs),
                             dtype=np.int64)
        self.cells = np.zeros(4 * cells, dtype=np.int64)
        self.rewards = np.zeros(a, dtype=np.int64)
        self.deaths = np.full((a, 2), -1, dtype=np.int64)


# ----------------------------------------------------------------------------------------
# The compiled step, one function per rule phase (the numbering of `env.rules` and
# docs/rules.md). Every phase edits the packed state in place; header counts are written as
# soon as a phase changes them, so each phase reads the state as the previous one left it.
#
# Speed note: LLVM inlines these small functions into `step_inplace`, but a call with array
# arguments inside a loop keeps numba's reference counting (atomic increments) around it.
# Measured, that cost about 15% of a search, so the explosion's ray is written out inside
# `_explode_due` rather than called per bomb (same for the search's legal-action check).


@njit(cache=True, nogil=True)
def _stops_bomb(code):
    """Whether a moving or kicked bomb cannot enter a cell holding ``code``: walls and
    power-ups (`env.rules._BOMB_BLOCKERS`)."""
    return (code == RIGID or code == WOOD or code == EXTRA_BOMB or code == INCR_RANGE
            or code == KICK)


@njit(cache=True, nogil=True)
def bomb_at(cfg, s, nbombs, cell):
    """Whether one of the first ``nbombs`` bombs lies on ``cell``."""
    bombs = cfg[C_BOMB]
    for j in range(nbombs):
        if s[bombs + BOMB_FIELDS * j + BOMB_POSITION] == cell:
            return True
    return False


@njit(cache=True, nogil=True)
def _take_item(cfg, s, cell):
    """The code a dying flame leaves on ``cell``: the item hidden there (removed from the
    item list, whose order is kept), else Passage."""
    items = cfg[C_ITEM]
    ni = s[H_ITEMS]
    for k in range(ni):
        o = items + ITEM_FIELDS * k
        if s[o + ITEM_CELL] == cell:
            code = s[o + ITEM_CODE]
            for m in range(o, items + ITEM_FIELDS * (ni - 1)):
                s[m] = s[m + ITEM_FIELDS]
            s[H_ITEMS] = ni - 1
            return code
    return PASSAGE


@njit(cache=True, nogil=True)
def _draw_flames(cfg, s):
    board, flames = cfg[C_BOARD], cfg[C_FLAME]
    for f in range(s[H_FLAMES]):
        s[board + s[flames + FLAME_FIELDS * f + FLAME_POSITION]] = FLAMES


@njit(cache=True, nogil=True)
def _draw_bombs(cfg, s):
    board, bombs = cfg[C_BOARD], cfg[C_BOMB]
    for j in range(s[H_BOMBS]):
        s[board + s[bombs + BOMB_FIELDS * j + BOMB_POSITION]] = BOMB


@njit(cache=True, nogil=True)
def _age_flames(cfg, s):
    """1. Flames age: a life-0 flame dies, leaving its cell's hidden item or Passage; the
    others lose a life (survivors keep their order) and are all drawn again."""
    board, flames = cfg[C_BOARD], cfg[C_FLAME]
    kept = 0
    for f in range(s[H_FLAMES]):
        o = flames + FLAME_FIELDS * f
        pos, life = s[o + FLAME_POSITION], s[o + FLAME_LIFE]
        if life == 0:
            s[board + pos] = _take_item(cfg, s, pos)
            continue
        k = flames + FLAME_FIELDS * kept
        s[k + FLAME_POSITION] = pos
        s[k + FLAME_LIFE] = life - 1
        s[k + FLAME_OWNERS] = s[o + FLAME_OWNERS]
        kept += 1
    s[H_FLAMES] = kept
    _draw_flames(cfg, s)


@njit(cache=True, nogil=True)
def _agent_intents(cfg, nb, s, actions, alive_ids, acts, a_cur, a_des):
    """2. Each living agent, in id order, leaves Passage behind; Bomb lays a bomb (life 10)
    when it has ammo and none lies on its cell; a move is wanted when the target is on the
    board and not a wall. Fills the per-mover arrays; returns how many agents are alive."""
    board, agents, bombs = cfg[C_BOARD], cfg[C_AGENT], cfg[C_BOMB]
    nalive = 0
    for i in range(cfg[C_AGENTS]):
        a = agents + AGENT_FIELDS * i
        if not s[a + AGENT_ALIVE]:
            continue
        k = nalive
        nalive += 1
        pos, act = s[a + AGENT_POSITION], actions[i]
        alive_ids[k] = i
        acts[k] = act
        a_cur[k] = pos
        a_des[k] = pos
        s[board + pos] = PASSAGE
        if act == LAY_BOMB:
            nbombs = s[H_BOMBS]
            if s[a + AGENT_AMMO] > 0 and not bomb_at(cfg, s, nbombs, pos):
                s[a + AGENT_AMMO] -= 1
                o = bombs + BOMB_FIELDS * nbombs
                s[o + BOMB_POSITION] = pos
                s[o + BOMB_LIFE] = NEW_BOMB_LIFE
                s[o + BOMB_BLAST_STRENGTH] = s[a + AGENT_BLAST_STRENGTH]
                s[o + BOMB_DIRECTION] = 0
                s[o + BOMB_OWNER] = i
                s[H_BOMBS] = nbombs + 1
        elif act != STOP:
            target = nb[pos, act]
            if target >= 0:
                code = s[board + target]
                if code != RIGID and code != WOOD:
                    a_des[k] = target
    return nalive


@njit(cache=True, nogil=True)
def _bomb_intents(cfg, nb, s, b_cur, b_des, kicked_by):
    """3. Each bomb, in list order, leaves Passage behind; a moving bomb wants the next
    cell along its direction unless that is off the board, a wall or a power-up. Returns
    whether any bomb wants to move."""
    board, bombs = cfg[C_BOARD], cfg[C_BOMB]
    moving = False
    for j in range(s[H_BOMBS]):
        o = bombs + BOMB_FIELDS * j
        pos = s[o + BOMB_POSITION]
        b_cur[j] = pos
        b_des[j] = pos
        kicked_by[j] = -1
        s[board + pos] = PASSAGE
        direction = s[o + BOMB_DIRECTION]
        if direction != 0:
            target = nb[pos, direction]
            if target >= 0 and not _stops_bomb(s[board + target]):
                b_des[j] = target
                moving = True
    return moving


@njit(cache=True, nogil=True)
def _may_conflict(nalive, a_cur, a_des, nbombs, b_cur):
    """`env.rules._may_conflict` with no bomb moving: whether some agent wants a cell that
    holds an agent or a bomb, or that an earlier agent wants. Most steps have none."""
    for k in range(nalive):
        d = a_des[k]
        if d == a_cur[k]:
            continue
        for m in range(nalive):
            if a_cur[m] == d:
                return True
        for j in range(nbombs):
            if b_cur[j] == d:
                return True
        for m in range(k):
            if a_des[m] != a_cur[m] and a_des[m] == d:
                return True
    return False


@njit(cache=True, nogil=True)
def _apply_moves(cfg, s, nalive, alive_ids, a_cur, a_des, nbombs, b_cur, b_des, kicked_by):
    """8. A bomb that neither moved nor was kicked stops; the others move. Agents that
    moved take their cells and pick up the power-up there."""
    board, agents, bombs = cfg[C_BOARD], cfg[C_AGENT], cfg[C_BOMB]
    for j in range(nbombs):
        o = bombs + BOMB_FIELDS * j
        if b_des[j] == b_cur[j] and kicked_by[j] < 0:
            s[o + BOMB_DIRECTION] = 0
        else:
            s[o + BOMB_POSITION] = b_des[j]
    for k in range(nalive):
        dest = a_des[k]
        if dest == a_cur[k]:
            continue
        a = agents + AGENT_FIELDS * alive_ids[k]
        s[a + AGENT_POSITION] = dest
        code = s[board + dest]
        if code == EXTRA_BOMB:
            s[a + AGENT_AMMO] = min(s[a + AGENT_AMMO] + 1, MAX_AMMO)
        elif code == INCR_RANGE:
            s[a + AGENT_BLAST_STRENGTH] = min(s[a + AGENT_BLAST_STRENGTH] + 1,
                                              cfg[C_BLAST_CAP])
        elif code == KICK:
            s[a + AGENT_CAN_KICK] = 1


@njit(cache=True, nogil=True)
def _tick_bombs(cfg, s):
    """9. Every bomb loses a life; one at 0, or now lying on flames, is due (life 0).
    Returns whether any is."""
    board, bombs = cfg[C_BOARD], cfg[C_BOMB]
    due = False
    for j in range(s[H_BOMBS]):
        o = bombs + BOMB_FIELDS * j
        s[o + BOMB_LIFE] -= 1
        if s[o + BOMB_LIFE] == 0:
            due = True
        elif s[board + s[o + BOMB_POSITION]] == FLAMES:
            s[o + BOMB_LIFE] = 0
            due = True
    return due


@njit(cache=True, nogil=True)
def _explode_due(cfg, nb, s, flamed, owners):
    """10. One round of explosions: every due bomb returns one ammo to its owner (dead or
    alive), flames its cross and leaves the list (the others keep their order). Rays read
    the board as it was before this step's explosions. Returns whether a remaining bomb now
    lies on a flamed cell (made due: the next round)."""
    board, agents, bombs = cfg[C_BOARD], cfg[C_AGENT], cfg[C_BOMB]
    remaining = 0
    for j in range(s[H_BOMBS]):
        o = bombs + BOMB_FIELDS * j
        if s[o + BOMB_LIFE] != 0:
            if remaining != j:
                keep = bombs + BOMB_FIELDS * remaining
                for f in range(BOMB_FIELDS):
                    s[keep + f] = s[o + f]
            remaining += 1
            continue
        owner = s[o + BOMB_OWNER]
        a = agents + AGENT_FIELDS * owner
        s[a + AGENT_AMMO] = min(s[a + AGENT_AMMO] + 1, MAX_AMMO)
        # Flame the bomb's cell and up to strength - 1 cells each way: a ray stops at the
        # edge, before rigid and after the first wood. ``owners`` gets the owner's bit.
        origin, bit = s[o + BOMB_POSITION], 1 << owner
        flamed[origin] = 1
        owners[origin] |= bit
        for direction in range(1, 5):
            cell = origin
            for _ in range(s[o + BOMB_BLAST_STRENGTH] - 1):
                cell = nb[cell, direction]
                if cell < 0:
                    break
                code = s[board + cell]
                if code == RIGID:
                    break
                flamed[cell] = 1
                owners[cell] |= bit
                if code == WOOD:
                    break
    s[H_BOMBS] = remaining
    chained = False
    for j in range(remaining):
        o = bombs + BOMB_FIELDS * j
        if flamed[s[o + BOMB_POSITION]]:
            s[o + BOMB_LIFE] = 0
            chained = True
    return chained


@njit(cache=True, nogil=True)
def _add_flames(cfg, s, flamed, owners):
    """11. A new flame (life 2) for every flamed cell, appended in cell order, owned by the
    bombs whose blasts covered the cell."""
    flames = cfg[C_FLAME]
    nf = s[H_FLAMES]
    for c in range(cfg[C_N] * cfg[C_N]):
        if flamed[c]:
            o = flames + FLAME_FIELDS * nf
            s[o + FLAME_POSITION] = c
            s[o + FLAME_LIFE] = NEW_FLAME_LIFE
            s[o + FLAME_OWNERS] = owners[c]
            nf += 1
    s[H_FLAMES] = nf


@njit(cache=True, nogil=True)
def _deaths(cfg, s, nalive, alive_ids, any_blast, owners, deaths):
    """12. A living agent on flames dies, blamed on (see `Workspace`) the owners of this
    step's blasts on its cell and on the owners of every flame there; the others are drawn
    on the board."""
    board, agents, flames = cfg[C_BOARD], cfg[C_AGENT], cfg[C_FLAME]
    for i in range(cfg[C_AGENTS]):
        deaths[i, DEATH_BLAST] = -1
        deaths[i, DEATH_FLAMES] = -1
    for k in range(nalive):
        i = alive_ids[k]
        a = agents + AGENT_FIELDS * i
        p = s[a + AGENT_POSITION]
        if s[board + p] == FLAMES:
            s[a + AGENT_ALIVE] = 0
            deaths[i, DEATH_BLAST] = owners[p] if any_blast else 0
            mask = 0
            for f in range(s[H_FLAMES]):
                o = flames + FLAME_FIELDS * f
                if s[o + FLAME_POSITION] == p:
                    mask |= s[o + FLAME_OWNERS]
            deaths[i, DEATH_FLAMES] = mask
        else:
            s[board + p] = AGENT0 + i


@njit(cache=True, nogil=True)
def step_inplace(cfg, nb, s, actions, ints, cells, rewards, deaths):
    """Advance packed state ``s`` by one step under ``actions`` (one per agent; dead agents'
    ignored), in place. Fills ``rewards`` and ``deaths``; returns whether the game is done.
    Actions must be in 0..5 (callers validate; the planner only draws legal codes).
    ``ints`` and ``cells`` are a `Workspace`'s scratch."""
    num_agents, max_bombs, n2 = cfg[C_AGENTS], cfg[C_MAX_BOMBS], cfg[C_N] * cfg[C_N]
    # Per-mover scratch: agents are indexed by their rank among the living (k), bombs by
    # their list index (j), as `env.rules` indexes its lists.
    alive_ids = ints[0:num_agents]
    acts = ints[num_agents:2 * num_agents]
    a_cur = ints[2 * num_agents:3 * num_agents]
    a_des = ints[3 * num_agents:4 * num_agents]
    kicker_of = ints[4 * num_agents:5 * num_agents]
    late_a = ints[5 * num_agents:7 * num_agents]
    o = 8 * num_agents
    b_cur = ints[o:o + max_bombs]
    b_des = ints[o + max_bombs:o + 2 * max_bombs]
    kicked_by = ints[o + 2 * max_bombs:o + 3 * max_bombs]
    late_b = ints[o + 3 * max_bombs:o + 5 * max_bombs]
    o += 6 * max_bombs
    crossings = ints[o:o + 4 * (num_agents + max_bombs)]
    a_occ = cells[0:n2]
    b_occ = cells[n2:2 * n2]
    flamed = cells[2 * n2:3 * n2]
    owners = cells[3 * n2:4 * n2]

    # The phases of `env.rules.step`, in its order and numbering.
    _age_flames(cfg, s)  # 1.
    nalive = _agent_intents(cfg, nb, s, actions, alive_ids, acts, a_cur, a_des)  # 2.
    bombs_move = _bomb_intents(cfg, nb, s, b_cur, b_des, kicked_by)  # 3.
    nbombs = s[H_BOMBS]
    if bombs_move or _may_conflict(nalive, a_cur, a_des, nbombs, b_cur):  # 4.-7.
        _resolve(cfg, nb, s, nalive, acts, a_cur, a_des, alive_ids, nbombs, b_cur, b_des,
                 kicked_by, kicker_of, late_a, late_b, crossings, a_occ, b_occ)
    _apply_moves(cfg, s, nalive, alive_ids, a_cur, a_des, nbombs, b_cur, b_des, kicked_by)  # 8.
    any_blast = nbombs > 0 and _tick_bombs(cfg, s)  # 9.
    if any_blast:
        for c in range(n2):
            flamed[c] = 0
            owners[c] = 0
        while _explode_due(cfg, nb, s, flamed, owners):  # 10., round by round
            pass
    _draw_bombs(cfg, s)  # 11.
    if any_blast:
        _add_flames(cfg, s, flamed, owners)
    _draw_flames(cfg, s)
    _deaths(cfg, s, nalive, alive_ids, any_blast, owners, deaths)  # 12.
    s[H_STEP] += 1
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
def _resolve(cfg, nb, s, nalive, acts, a_cur, a_des, alive_ids, nbombs, b_cur, b_des,
             kicked_by, kicker_of, late_a, late_b, crossings, a_occ, b_occ):
    """Phases 4-7 of `env.rules._resolve_moves`, over index arrays instead of dicts."""
    board, agents, bombs = cfg[C_BOARD], cfg[C_AGENT], cfg[C_BOMB]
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
    for c in range(cfg[C_N] * cfg[C_N]):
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
        ok = (s[agents + AGENT_FIELDS * alive_ids[k] + AGENT_CAN_KICK] != 0 and target >= 0
              and a_occ[target] == 0 and b_occ[target] == 0
              and not _stops_bomb(s[board + target]))
        if ok:
            b_occ[d] = 0
            late_b[2 * nlb] = j
            late_b[2 * nlb + 1] = target
            nlb += 1
            kicked_by[j] = k
            kicker_of[k] = j
            s[bombs + BOMB_FIELDS * j + BOMB_DIRECTION] = direction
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
    alive = cfg[C_AGENT] + AGENT_ALIVE  # agent i's alive flag: s[alive + AGENT_FIELDS * i]
    nalive = 0
    last = -1
    for i in range(num_agents):
        if s[alive + AGENT_FIELDS * i]:
            nalive += 1
            last = i
    over_time = s[H_STEP] >= cfg[C_MAX_STEPS]
    if cfg[C_TYPE] == _TEAM:
        # Teams (0, 2) and (1, 3): a team wins when every living agent belongs to it.
        a0, a1 = s[alive] != 0, s[alive + AGENT_FIELDS] != 0
        a2, a3 = s[alive + 2 * AGENT_FIELDS] != 0, s[alive + 3 * AGENT_FIELDS] != 0
        alive0 = a0 or a2
        alive1 = a1 or a3
        exact0 = a0 and a2 and not alive1
        exact1 = a1 and a3 and not alive0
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
            if cfg[C_TYPE] == _FFA and not s[alive + AGENT_FIELDS * i]:
                rewards[i] = -1
            else:
                rewards[i] = 0
        return False
    for i in range(num_agents):
        if nalive == 1:
            rewards[i] = 1 if i == last else -1
        elif over_time:
            rewards[i] = -1
        elif cfg[C_TYPE] == _FFA and not s[alive + AGENT_FIELDS * i]:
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
        from ..rules import StepResult, outcome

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
        info.update(death_info(ws.deaths))
        return StepResult(new_state, rewards, ref_done, info)


def kernel_step(state: State, actions: Sequence[int]):
    """`env.rules.step` computed by the kernel (a cached `KernelStepper` per config)."""
    return _stepper(state.config)(state, actions)


@lru_cache(maxsize=None)
def _stepper(config: GameConfig) -> KernelStepper:
    return KernelStepper(config)


__all__ = ["AGENT_ALIVE", "AGENT_AMMO", "AGENT_BLAST_STRENGTH", "AGENT_CAN_KICK", "AGENT_FIELDS",
           "AGENT_POSITION", "bomb_at", "BOMB_BLAST_STRENGTH", "BOMB_DIRECTION", "BOMB_FIELDS",
           "BOMB_LIFE", "BOMB_OWNER", "BOMB_POSITION", "C_AGENT", "C_AGENTS", "C_BLAST_CAP",
           "C_BOARD", "C_BOMB", "C_FLAME", "C_ITEM", "C_MAX_BOMBS", "C_MAX_FLAMES", "C_MAX_ITEMS",
           "C_MAX_STEPS", "C_N", "C_SIZE", "C_TYPE", "capacity_problems", "DEATH_BLAST",
           "DEATH_FLAMES", "death_info", "FLAME_FIELDS", "FLAME_LIFE", "FLAME_OWNERS",
           "FLAME_POSITION", "H_BOMBS", "H_FLAMES", "H_ITEMS", "H_STEP", "HEADER", "ITEM_CELL",
           "ITEM_CODE", "ITEM_FIELDS", "kernel_step", "KernelCapacityError", "KernelStepper",
           "Layout", "layout", "outcome_inplace", "pack", "step_inplace", "unpack", "Workspace"]
