"""The rule-based agent's decision compiled: `env.agents.rule_based` on numba, from the
kernel's packed state or from an observation dict's arrays.

`env.agents.rule_based.RuleBasedAgent` (``rule-based-py``) is the readable reference. Its
two searches run on Python-int bitboards and cost tens of microseconds a decision, which
is most of a training frame against it and all of a rule-based rollout inside the planner.
This module makes the same decision, rule for rule, in one compiled call:

* the same **view**: what the agent's observation shows (`env.observe.observe`): the board
  with fog outside the view window in partially observed games, the bombs and flames in
  view only, a cell's flame life taken from the last flame listed on it, enemies by the
  game's teams. `decide_packed` reads it straight from the packed state (no observation
  dict, `_read_packed`); `decide_cells` takes the dict's arrays (`_read_cells`);
* the same **breadth-first search**, **time-aware escape check** (bombs played forward with
  chains, burnt wood and kicked bombs' paths), **wariness** (enemy reach) and priorities
  (1) to (7), on 128-bit bitboards held as two ``uint64`` words (``lo``: cells 0..63,
  ``hi``: cells 64..127; an 11 x 11 board has 121 cells);
* the same **random draws**: both agents draw from a SplitMix64 stream
  (`env.agents.rule_based.SplitMix64`), one number for each choice among several options,
  and pick option ``draw % count`` in ascending action order, so from the same seed they
  consume the same numbers and choose the same actions. `tests/test_rule_based_twin.py`
  holds the two to that on tens of thousands of states.

The agent built on these functions (``rule-based``) is `env.agents.compiled_rule_based`;
the planner's compiled search calls them directly (`planner_service.jit_search`), as do
the workers' kernel games (`decide_seats`). The parameters both agents share are in
`env.constants` (``RULE_*``, ``SPLITMIX_*``).

An agent is one small ``int64`` vector the caller owns (`new_memory`): who it is (agent id,
enemies as a bit set of ids, view radius, wariness), its random stream's state, and its last
6 cells (the count, then the cells, oldest first).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..config import GameConfig
from ..constants import (AGENT0, BOMB, EXTRA_BOMB, FLAMES, FOG, INCR_RANGE, KICK, LAY_BOMB,
                         NEW_BOMB_LIFE, RIGID, RULE_ENEMY_RANGE, RULE_FLAME_STEPS,
                         RULE_HORIZON, RULE_POWERUP_RANGE, RULE_RECENT_LENGTH,
                         RULE_SEARCH_DEPTH, RULE_WARINESS, RULE_WOOD_RANGE, SPLITMIX_GAMMA,
                         SPLITMIX_MIX1, SPLITMIX_MIX2, STOP, WOOD)
from .kernel import (AGENT_AMMO, AGENT_BLAST_STRENGTH, AGENT_CAN_KICK, AGENT_FIELDS,
                     AGENT_POSITION, BOMB_BLAST_STRENGTH, BOMB_DIRECTION, BOMB_FIELDS, BOMB_LIFE,
                     BOMB_POSITION, C_AGENT, C_BOARD, C_BOMB, C_FLAME, C_N, FLAME_FIELDS,
                     FLAME_LIFE, FLAME_POSITION, H_BOMBS, H_FLAMES, layout, njit)

try:
    from numba import config as _numba_config
    JIT_ENABLED = not _numba_config.DISABLE_JIT
except ImportError:  # pragma: no cover - exercised only without numba
    JIT_ENABLED = False

CACHE_DEPENDS = ("env/constants.py", "env/compiled/kernel.py")
"""Compiled against these modules' functions and integer constants: a change there must
recompile here (`env.compiled.jit_cache.refresh_caches`)."""

HORIZON, FLAME_STEPS, SEARCH_DEPTH = RULE_HORIZON, RULE_FLAME_STEPS, RULE_SEARCH_DEPTH
ENEMY_RANGE, POWERUP_RANGE, WOOD_RANGE = RULE_ENEMY_RANGE, RULE_POWERUP_RANGE, RULE_WOOD_RANGE
RECENT_LENGTH, WARINESS = RULE_RECENT_LENGTH, RULE_WARINESS

_U0 = np.uint64(0)
_U1 = np.uint64(1)
_U64 = np.uint64(64)
_GAMMA = np.uint64(SPLITMIX_GAMMA)
_MIX1 = np.uint64(SPLITMIX_MIX1)
_MIX2 = np.uint64(SPLITMIX_MIX2)
_S30, _S27, _S31 = np.uint64(30), np.uint64(27), np.uint64(31)
_UP, _DOWN, _LEFT, _RIGHT = 1, 2, 3, 4
_STOP, _LAY_BOMB = STOP, LAY_BOMB
_RIGID, _WOOD, _BOMB, _FLAMES, _FOG, _AGENT0 = RIGID, WOOD, BOMB, FLAMES, FOG, AGENT0
_EXTRA_BOMB, _INCR_RANGE, _KICK = EXTRA_BOMB, INCR_RANGE, KICK
_HORIZON, _FLAME_STEPS, _NEW_BOMB_LIFE = HORIZON, FLAME_STEPS, NEW_BOMB_LIFE
_DEPTH, _ENEMY_RANGE, _POWERUP_RANGE, _WOOD_RANGE = (SEARCH_DEPTH, ENEMY_RANGE,
                                                     POWERUP_RANGE, WOOD_RANGE)
_RECENT = RECENT_LENGTH
# Fields of an agent's memory vector (`new_memory`).
MEM_ME, MEM_ENEMIES, MEM_VIEW, MEM_WARINESS, MEM_RNG, MEM_COUNT, MEM_RECENT = 0, 1, 2, 3, 4, 5, 6
MEM_LEN = MEM_RECENT + RECENT_LENGTH
_MEM_RNG, _MEM_COUNT, _MEM_RECENT, _MEM_WARINESS = MEM_RNG, MEM_COUNT, MEM_RECENT, MEM_WARINESS
_MEM_ME, _MEM_ENEMIES, _MEM_VIEW = MEM_ME, MEM_ENEMIES, MEM_VIEW


def new_memory(agent_id: int, config: GameConfig, wariness: int, stream: int,
               out: np.ndarray | None = None) -> np.ndarray:
    """The memory vector of agent ``agent_id`` of a ``config`` game with an empty history
    and random stream state ``stream`` (written into ``out`` when given)."""
    mem = np.zeros(MEM_LEN, dtype=np.int64) if out is None else out
    team = config.team_of(agent_id)
    mem[:] = 0
    mem[MEM_ME] = agent_id
    mem[MEM_ENEMIES] = sum(1 << i for i in range(config.num_agents) if i not in team)
    mem[MEM_VIEW] = -1 if config.view_size is None else int(config.view_size)
    mem[MEM_WARINESS] = wariness
    # The stream's 64-bit state, stored in an int64 slot (same bits).
    mem[MEM_RNG] = np.array([stream], dtype=np.uint64).view(np.int64)[0]
    return mem


# Scratch of one decision (`new_scratch`): rows of an int64 table (the bomb and flame lists,
# the explosion order's bookkeeping, per-action results, then one row per bomb for its path)
# and of a uint64 table of bitboards (one per row).
R_BC, R_BL, R_BS, R_BD, R_FC, R_FS = 0, 1, 2, 3, 4, 5
R_WHEN, R_DONE, R_INGROUP, R_GROUP, R_STATUS, R_CALM_AT, R_LASTS, R_WARY_AT = (
    6, 7, 8, 9, 10, 11, 12, 13)
R_PATHS = 14
U_FIRE, U_OPENED, U_CALM = 0, HORIZON + 1, 2 * (HORIZON + 1)
U_DIST = U_CALM + HORIZON + 2
U_NONE = U_DIST + SEARCH_DEPTH + 1
U_CUT = U_NONE + 1


_R_BC, _R_BL, _R_BS, _R_BD, _R_FC, _R_FS = R_BC, R_BL, R_BS, R_BD, R_FC, R_FS
_R_WHEN, _R_DONE, _R_INGROUP, _R_GROUP = R_WHEN, R_DONE, R_INGROUP, R_GROUP
_R_STATUS, _R_CALM_AT, _R_LASTS, _R_WARY_AT, _R_PATHS = (R_STATUS, R_CALM_AT, R_LASTS,
                                                         R_WARY_AT, R_PATHS)
_U_FIRE, _U_OPENED, _U_CALM, _U_DIST, _U_NONE, _U_CUT = (U_FIRE, U_OPENED, U_CALM, U_DIST,
                                                         U_NONE, U_CUT)


def new_scratch(n: int, wariness: int = WARINESS) -> tuple[np.ndarray, np.ndarray]:
    """``(ints, bits)``: the scratch tables a decision on an n x n board works in (room for
    an enemy reach of ``wariness`` moves; a larger one allocates its own)."""
    cells = n * n
    ints = np.zeros((R_PATHS + cells + 1, max(cells + 1, HORIZON + 1)), dtype=np.int64)
    bits = np.zeros((U_CUT + wariness + 1, 2), dtype=np.uint64)
    return ints, bits


# Fields of the masks vector (`board_masks`).
M_N, M_FULL, M_NOT_COL0, M_NOT_LAST_COL = 0, 1, 3, 5
MASKS_LEN = 7


def board_masks(n: int) -> np.ndarray:
    """``uint64[7]``: n, then the (lo, hi) words of the full board, of every column but the
    first, and of every column but the last (the bitboard shifts' edge masks)."""
    if not 1 <= n <= 11:
        raise ValueError(f"the compiled rule-based agent plays boards of 1..11 cells a side, "
                         f"not {n}")
    full = (1 << (n * n)) - 1
    col0 = sum(1 << (r * n) for r in range(n))
    last = sum(1 << (r * n + n - 1) for r in range(n))
    out = np.zeros(MASKS_LEN, dtype=np.uint64)
    out[M_N] = n
    for k, value in ((M_FULL, full), (M_NOT_COL0, full & ~col0),
                     (M_NOT_LAST_COL, full & ~last)):
        out[k] = value & (2**64 - 1)
        out[k + 1] = value >> 64
    out.setflags(write=False)
    return out


# ----------------------------------------------------------------------------------------
# 128-bit bitboards as (lo, hi) tuples of uint64


@njit(cache=True, nogil=True)
def _bit(cell):
    if cell < 64:
        return (_U1 << np.uint64(cell), _U0)
    return (_U0, _U1 << np.uint64(cell - 64))


@njit(cache=True, nogil=True)
def _has(b, cell):
    if cell < 64:
        return (b[0] >> np.uint64(cell)) & _U1 != _U0
    return (b[1] >> np.uint64(cell - 64)) & _U1 != _U0


@njit(cache=True, nogil=True)
def _or(a, b):
    return (a[0] | b[0], a[1] | b[1])


@njit(cache=True, nogil=True)
def _and(a, b):
    return (a[0] & b[0], a[1] & b[1])


@njit(cache=True, nogil=True)
def _andnot(a, b):
    return (a[0] & ~b[0], a[1] & ~b[1])


@njit(cache=True, nogil=True)
def _any(a):
    return (a[0] | a[1]) != _U0


@njit(cache=True, nogil=True)
def _row(arr, i):
    return (arr[i, 0], arr[i, 1])


@njit(cache=True, nogil=True)
def _put(arr, i, b):
    arr[i, 0] = b[0]
    arr[i, 1] = b[1]


@njit(cache=True, nogil=True)
def _shl(a, k):
    return (a[0] << k, (a[1] << k) | (a[0] >> (_U64 - k)))


@njit(cache=True, nogil=True)
def _shr(a, k):
    return ((a[0] >> k) | (a[1] << (_U64 - k)), a[1] >> k)


@njit(cache=True, nogil=True)
def _full(m):
    return (m[M_FULL], m[M_FULL + 1])


@njit(cache=True, nogil=True)
def _shift(a, action, m):
    """The cells one ``action`` away from the cells of ``a`` (`rule_based.shift`)."""
    n = m[M_N]
    if action == _UP:
        return _shr(a, n)
    if action == _DOWN:
        return _and(_shl(a, n), _full(m))
    if action == _LEFT:
        return _and(_shr(a, _U1), (m[M_NOT_LAST_COL], m[M_NOT_LAST_COL + 1]))
    if action == _RIGHT:
        return _and(_shl(a, _U1), (m[M_NOT_COL0], m[M_NOT_COL0 + 1]))
    return a


@njit(cache=True, nogil=True)
def _expand(a, m):
    """``a`` plus every cell one move away (`rule_based.expand`)."""
    out = _or(a, _shift(a, _UP, m))
    out = _or(out, _shift(a, _DOWN, m))
    out = _or(out, _shift(a, _LEFT, m))
    return _or(out, _shift(a, _RIGHT, m))


# ----------------------------------------------------------------------------------------
# The random stream and picking among options (bit a of ``options``: action a)


def _draw_interpreted(mem):
    """`_draw` on Python ints, for runs without the JIT (numpy's scalars would warn of the
    wrap-around that the compiled code relies on)."""
    mask = (1 << 64) - 1
    z = (int(mem[_MEM_RNG]) + int(_GAMMA)) & mask
    mem[_MEM_RNG] = z - (1 << 64) if z >> 63 else z
    z = ((z ^ (z >> 30)) * int(_MIX1)) & mask
    z = ((z ^ (z >> 27)) * int(_MIX2)) & mask
    return np.uint64(z ^ (z >> 31))


def _draw_compiled(mem):
    """The next SplitMix64 number of the stream whose state is ``mem[MEM_RNG]`` (the int64
    slot holds the uint64 state's bits)."""
    z = np.uint64(mem[_MEM_RNG]) + _GAMMA
    mem[_MEM_RNG] = np.int64(z)
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


_draw = (njit(cache=True, nogil=True)(_draw_compiled) if JIT_ENABLED else _draw_interpreted)


@njit(cache=True, nogil=True)
def _pick(options, rng):
    """One of the actions in the bit set ``options`` (`RuleBasedAgent._pick`): the only one,
    or the ``draw % count``-th in ascending order."""
    count = 0
    for a in range(6):
        if options >> a & 1:
            count += 1
    k = 0
    if count > 1:
        k = int(_draw(rng) % np.uint64(count))
    for a in range(6):
        if options >> a & 1:
            if k == 0:
                return a
            k -= 1
    return _STOP


# ----------------------------------------------------------------------------------------
# The escape check (`rule_based.danger`, `_blast`, `outlook`, `enemy_reach`)


@njit(cache=True, nogil=True)
def _blast(nb, rigid, wood, cell, strength, burnt):
    """``(cells, wood hit)`` of an explosion at ``cell`` (`rule_based._blast`)."""
    cells = _bit(cell)
    hit = (_U0, _U0)
    solid = _andnot(wood, burnt)
    for action in range(1, 5):
        cur = cell
        for _ in range(strength - 1):
            cur = nb[cur, action]
            if cur < 0 or _has(rigid, cur):
                break
            cells = _or(cells, _bit(cur))
            if _has(solid, cur):
                hit = _or(hit, _bit(cur))
                break
    return cells, hit


@njit(cache=True, nogil=True)
def _danger(m, nb, rigid, wood, powerups, bc, bl, bs, bd, nview, nbombs, fc, fs, nflames,
            fire, opened, calm, paths, when, done, ingroup, group):
    """Play bombs 0..nbombs-1 forward (those from ``nview`` on are about to be laid, not
    seen): fills ``fire``, ``opened`` and ``calm`` as `rule_based.danger` and returns its
    horizon."""
    fire[:, :] = 0
    opened[:, :] = 0
    seen_bombs = (_U0, _U0)
    for j in range(nview):
        seen_bombs = _or(seen_bombs, _bit(bc[j]))
    stoppers = _or(_or(rigid, wood), powerups)
    for j in range(nbombs):
        if bd[j] != 0:
            cell = bc[j]
            paths[j, 0] = cell
            stop = _or(stoppers, _andnot(seen_bombs, _bit(cell)) if j < nview else seen_bombs)
            for t in range(1, bl[j] + 1):
                nxt = nb[cell, bd[j]]
                if nxt >= 0 and not _has(stop, nxt):
                    cell = nxt
                paths[j, t] = cell
    last = 0
    for f in range(nflames):
        cell_bit = _bit(fc[f])
        for t in range(1, min(fs[f], _HORIZON) + 1):
            _put(fire, t, _or(_row(fire, t), cell_bit))
        t = min(fs[f] + 1, _HORIZON)
        _put(opened, t, _or(_row(opened, t), cell_bit))
        last = max(last, fs[f])
    for j in range(nbombs):
        when[j] = bl[j]
        done[j] = False
        ingroup[j] = False
        if bd[j] != 0:
            for t in range(1, when[j]):
                if _has(_row(fire, t), paths[j, t]):
                    when[j] = t
                    break
    burnt = (_U0, _U0)
    remaining = nbombs
    while remaining > 0:
        t = -1
        for j in range(nbombs):
            if not done[j] and (t < 0 or when[j] < t):
                t = when[j]
        glen = 0
        for j in range(nbombs):
            if not done[j] and when[j] == t:
                group[glen] = j
                glen += 1
                ingroup[j] = True
        new_burnt = (_U0, _U0)
        k = 0
        while k < glen:
            j = group[k]
            k += 1
            done[j] = True
            remaining -= 1
            if bd[j] == 0:
                cells, hit = _blast(nb, rigid, wood, bc[j], bs[j], burnt)
                occupied = _bit(bc[j])
            else:
                # Unknown where an agent stops it: every cell of its path may be the centre.
                cells = (_U0, _U0)
                hit = (_U0, _U0)
                occupied = (_U0, _U0)
                for p in range(min(t, bl[j]) + 1):
                    c, h = _blast(nb, rigid, wood, paths[j, p], bs[j], burnt)
                    cells = _or(cells, c)
                    hit = _or(hit, h)
                    occupied = _or(occupied, _bit(paths[j, p]))
            new_burnt = _or(new_burnt, hit)
            for t2 in range(t, min(t + _FLAME_STEPS, _HORIZON + 1)):
                _put(fire, t2, _or(_row(fire, t2), cells))
            if t + _FLAME_STEPS <= _HORIZON:
                _put(opened, t + _FLAME_STEPS, _or(_row(opened, t + _FLAME_STEPS), occupied))
            last = max(last, t + _FLAME_STEPS - 1)
            for o in range(nbombs):
                if done[o] or ingroup[o]:
                    continue
                at = bc[o] if bd[o] == 0 else paths[o, min(t, bl[o])]
                if _has(cells, at):
                    when[o] = t
                    group[glen] = o
                    glen += 1
                    ingroup[o] = True
        burnt = _or(burnt, new_burnt)
    horizon = min(max(last + 1, 1), _HORIZON)
    _put(calm, horizon + 1, _full(m))
    for t in range(horizon, -1, -1):
        _put(calm, t, _andnot(_row(calm, t + 1), _row(fire, t)))
    return horizon


@njit(cache=True, nogil=True)
def _outlook(m, pos, blocked, fire, opened, calm, horizon, first, stay_only, on_bomb,
             contested, ncontested):
    """`rule_based.outlook` as ``(status, calm_at, lasts)``: status -1 when the move is not
    possible, 0 when no continuation survives, 1 when one does."""
    pos_bit = _bit(pos)
    free = _andnot(_full(m), blocked)
    if on_bomb:
        free = _andnot(free, pos_bit)
    free = _or(free, _row(opened, 1))
    if stay_only or first == _STOP:
        reach = pos_bit
    else:
        reach = _and(_shift(pos_bit, first, m), free)
        if not _any(reach):
            return -1, 0, 0
    for t in range(1, horizon + 1):
        free = _or(free, _row(opened, t))
        if t > 1:
            reach = _or(_and(_expand(reach, m), free), _and(reach, pos_bit))
        reach = _andnot(reach, _row(fire, t))
        if ncontested > 0:
            reach = _andnot(reach, _row(contested, min(t, ncontested - 1)))
        if not _any(reach):
            return 0, -1, t - 1
        if _any(_and(reach, _row(calm, t))):
            return 1, t, horizon
    return 1, horizon, horizon


@njit(cache=True, nogil=True)
def _enemy_reach(m, pos, blocked, enemies, steps, out):
    """`rule_based.enemy_reach` into rows 0..steps of ``out``."""
    free = _andnot(_andnot(_full(m), blocked), _bit(pos))
    reach = enemies
    _put(out, 0, reach)
    for k in range(1, steps + 1):
        reach = _or(_and(_expand(reach, m), free), enemies)
        _put(out, k, reach)


# ----------------------------------------------------------------------------------------
# The breadth-first search (`rule_based.search`, `first_moves_to`)


@njit(cache=True, nogil=True)
def _search(m, pos, blocked, dist):
    """Breadth-first layers from ``pos`` into rows of ``dist``; returns how many."""
    free = _andnot(_full(m), blocked)
    seen = _bit(pos)
    frontier = seen
    _put(dist, 0, seen)
    count = 1
    for _ in range(_DEPTH):
        frontier = _andnot(_and(_expand(frontier, m), free), seen)
        if not _any(frontier):
            break
        seen = _or(seen, frontier)
        _put(dist, count, frontier)
        count += 1
    return count


@njit(cache=True, nogil=True)
def _first_moves_to(m, pos, dist, ndist, goal, within):
    """``(distance, first actions as a bit set)`` towards the nearest cells of ``goal``
    within ``within`` steps: distance -1 when there is none, 0 when standing on one."""
    d = -1
    found = (_U0, _U0)
    for k in range(min(ndist, within + 1)):
        found = _and(_row(dist, k), goal)
        if _any(found):
            d = k
            break
    if d < 0:
        return -1, 0
    for k in range(d - 1, 0, -1):
        found = _and(_expand(found, m), _row(dist, k))
    moves = 0
    if d > 0:
        pos_bit = _bit(pos)
        for a in range(1, 5):
            if _any(_and(_shift(pos_bit, a, m), found)):
                moves |= 1 << a
    return d, moves


# ----------------------------------------------------------------------------------------
# The decision (`RuleBasedAgent.decide`)


@njit(cache=True, nogil=True)
def _decide(m, nb, pos, rigid, wood, powerups, blocked, enemies, bc, bl, bs, bd, nview,
            fc, fs, nflames, ammo, strength, mem, iw, uw):  # noqa: C901
    wariness = mem[_MEM_WARINESS]
    rng = mem
    fire = uw[_U_FIRE:_U_FIRE + _HORIZON + 1]
    opened = uw[_U_OPENED:_U_OPENED + _HORIZON + 1]
    calm = uw[_U_CALM:_U_CALM + _HORIZON + 2]
    no_contest = uw[_U_NONE:_U_NONE + 1]
    paths = iw[_R_PATHS:]
    when = iw[_R_WHEN]
    done = iw[_R_DONE]
    ingroup = iw[_R_INGROUP]
    group = iw[_R_GROUP]
    status = iw[_R_STATUS]
    calm_at = iw[_R_CALM_AT]
    lasts = iw[_R_LASTS]
    on_bomb = False
    for j in range(nview):
        if bc[j] == pos:
            on_bomb = True
    horizon = 0
    if nview > 0 or nflames > 0:
        horizon = _danger(m, nb, rigid, wood, powerups, bc, bl, bs, bd, nview, nview, fc, fs,
                          nflames, fire, opened, calm, paths, when, done, ingroup, group)
        for a in range(5):
            status[a], calm_at[a], lasts[a] = _outlook(m, pos, blocked, fire, opened, calm,
                                                       horizon, a, False, on_bomb,
                                                       no_contest, 0)
    else:  # nothing burns or will burn: every possible move is safe for good
        free = _andnot(_full(m), blocked)
        for a in range(5):
            if a == _STOP or _any(_and(_shift(_bit(pos), a, m), free)):
                status[a], calm_at[a], lasts[a] = 1, 1, 1
            else:
                status[a] = -1
    safe = 0
    for a in range(5):
        if status[a] == 1:
            safe |= 1 << a

    # (1) A blast will reach this cell: head for the soonest lasting shelter.
    if not (status[_STOP] == 1 and calm_at[_STOP] <= 1):
        if safe and wariness and _any(enemies):
            if uw.shape[0] >= _U_CUT + wariness + 1:
                cut = uw[_U_CUT:_U_CUT + wariness + 1]
            else:
                cut = np.zeros((wariness + 1, 2), dtype=np.uint64)
            _enemy_reach(m, pos, blocked, enemies, wariness, cut)
            sure = 0
            best = 1 << 30
            wary_at = iw[_R_WARY_AT]
            for a in range(5):
                if safe >> a & 1:
                    st, wary_at[a], _ = _outlook(m, pos, blocked, fire, opened, calm, horizon,
                                                 a, False, on_bomb, cut, wariness + 1)
                    if st == 1:
                        sure |= 1 << a
                        best = min(best, wary_at[a])
            if sure:
                options = 0
                for a in range(5):
                    if sure >> a & 1 and wary_at[a] == best:
                        options |= 1 << a
                return _pick(options, rng)
        if safe:
            best = 1 << 30
            for a in range(5):
                if safe >> a & 1:
                    best = min(best, calm_at[a])
            options = 0
            for a in range(5):
                if safe >> a & 1 and calm_at[a] == best:
                    options |= 1 << a
            return _pick(options, rng)
        longest = -(1 << 30)
        for a in range(5):
            if status[a] >= 0:
                longest = max(longest, lasts[a])
        options = 0
        for a in range(5):
            if status[a] >= 0 and lasts[a] == longest:
                options |= 1 << a
        return _pick(options, rng)

    # Errands only step onto cells no known blast will reach.
    steady = 0
    for a in range(5):
        if safe >> a & 1 and calm_at[a] <= 1:
            steady |= 1 << a
    dist = uw[_U_DIST:_U_DIST + _DEPTH + 1]
    ndist = _search(m, pos, blocked, dist)
    can_bomb = ammo > 0 and not on_bomb
    # (2) An enemy is adjacent: bomb it if an escape remains afterwards.
    enemy_d, enemy_moves = _first_moves_to(m, pos, dist, ndist,
                                           _andnot(_expand(enemies, m), enemies),
                                           _ENEMY_RANGE - 1)
    if enemy_d == 0 and can_bomb and _bomb_is_safe(m, nb, pos, rigid, wood, powerups,
                                                   blocked, bc, bl, bs, bd, nview, fc, fs,
                                                   nflames, strength, fire, opened, calm,
                                                   paths, when, done, ingroup, group,
                                                   no_contest):
        return _LAY_BOMB
    # (3) An enemy within 3 steps: go next to it.
    moves = enemy_moves & steady
    if moves:
        return _pick(moves, rng)
    # (4) A power-up within 2 steps.
    _, moves = _first_moves_to(m, pos, dist, ndist, powerups, _POWERUP_RANGE)
    moves &= steady
    if moves:
        return _pick(moves, rng)
    # (5) Next to wood: bomb it if it can escape.
    beside_wood = _andnot(_expand(wood, m), wood)
    wood_d, wood_moves = _first_moves_to(m, pos, dist, ndist, beside_wood, _WOOD_RANGE - 1)
    if wood_d == 0 and can_bomb and _bomb_is_safe(m, nb, pos, rigid, wood, powerups, blocked,
                                                  bc, bl, bs, bd, nview, fc, fs, nflames,
                                                  strength, fire, opened, calm, paths, when,
                                                  done, ingroup, group, no_contest):
        return _LAY_BOMB
    # (6) Wood within 2 steps, with a bomb in hand.
    if ammo > 0:
        moves = wood_moves & steady
        if moves:
            return _pick(moves, rng)
    # (7) Wander: safe moves (cells off every blast first), not back to recent cells.
    calm_moves = steady if steady else safe
    walks = calm_moves & ~1
    if not walks:
        return _STOP
    count = mem[_MEM_COUNT]
    fresh = 0
    oldest = -1
    for a in range(1, 5):
        if walks >> a & 1:
            dest = nb[pos, a]
            seen_at = -1  # the last index of dest among the recent cells, oldest first
            for i in range(count):
                if mem[_MEM_RECENT + i] == dest:
                    seen_at = i
            if seen_at < 0:
                fresh |= 1 << a
            else:
                oldest = max(oldest, count - 1 - seen_at)
    if fresh:
        return _pick(fresh, rng)
    # All recently seen (a dead end): back out by the cell seen longest ago.
    options = 0
    for a in range(1, 5):
        if walks >> a & 1:
            dest = nb[pos, a]
            seen_at = -1
            for i in range(count):
                if mem[_MEM_RECENT + i] == dest:
                    seen_at = i
            if count - 1 - seen_at == oldest:
                options |= 1 << a
    return _pick(options, rng)


@njit(cache=True, nogil=True)
def _bomb_is_safe(m, nb, pos, rigid, wood, powerups, blocked, bc, bl, bs, bd, nview, fc, fs,
                  nflames, strength, fire, opened, calm, paths, when, done, ingroup, group,
                  no_contest):
    """Whether, after laying a bomb here now, some escape outlives every blast (the bomb
    goes in slot ``nview`` of the bomb arrays, which the callers size for it)."""
    bc[nview] = pos
    bl[nview] = _NEW_BOMB_LIFE
    bs[nview] = strength
    bd[nview] = 0
    horizon = _danger(m, nb, rigid, wood, powerups, bc, bl, bs, bd, nview, nview + 1, fc, fs,
                      nflames, fire, opened, calm, paths, when, done, ingroup, group)
    st, _, _ = _outlook(m, pos, blocked, fire, opened, calm, horizon, _STOP, True, True,
                        no_contest, 0)
    return st == 1


@njit(cache=True, nogil=True)
def _remember(mem, pos):
    count = mem[_MEM_COUNT]
    if count < _RECENT:
        mem[_MEM_RECENT + count] = pos
        mem[_MEM_COUNT] = count + 1
    else:
        for i in range(_RECENT - 1):
            mem[_MEM_RECENT + i] = mem[_MEM_RECENT + i + 1]
        mem[_MEM_RECENT + _RECENT - 1] = pos


@njit(cache=True, nogil=True)
def _read_cells(nb, board, life, strength_map, direction, flame_life, pos, enemy_ids, iw):
    """`rule_based.read_observation` of flat per-cell arrays: ``(ok, rigid, wood,
    powerups, blocked, enemies, bombs (cell, life, strength, direction arrays with a spare
    slot), bomb count, flames (cell, steps), flame count)``; ``ok`` is False for a bomb life
    outside 1..10 or a direction outside 0..4 (not an observation of this game)."""
    n2 = nb.shape[0]
    rigid = (_U0, _U0)
    wood = (_U0, _U0)
    powerups = (_U0, _U0)
    walls = (_U0, _U0)
    enemies = (_U0, _U0)
    nview = 0
    nflames = 0
    for c in range(n2):
        code = board[c]
        b = _bit(c)
        if code == _RIGID:
            rigid = _or(rigid, b)
        elif code == _WOOD:
            wood = _or(wood, b)
        elif code == _EXTRA_BOMB or code == _INCR_RANGE or code == _KICK:
            powerups = _or(powerups, b)
        if (code == _RIGID or code == _WOOD or code == _BOMB or code == _FLAMES
                or code == _FOG or (_AGENT0 <= code < _AGENT0 + 4)):
            walls = _or(walls, b)
        if _AGENT0 <= code < _AGENT0 + 4 and enemy_ids >> (code - _AGENT0) & 1:
            enemies = _or(enemies, b)
        if strength_map[c] != 0:
            nview += 1
        if flame_life[c] != 0:
            nflames += 1
    bc = iw[_R_BC]
    bl = iw[_R_BL]
    bs = iw[_R_BS]
    bd = iw[_R_BD]
    fc = iw[_R_FC]
    fs = iw[_R_FS]
    ok = True
    j = 0
    f = 0
    for c in range(n2):
        if strength_map[c] != 0:
            bc[j] = c
            bl[j] = int(life[c])
            bs[j] = int(strength_map[c])
            bd[j] = int(direction[c])
            if not (1 <= bl[j] <= _NEW_BOMB_LIFE and 0 <= bd[j] <= 4):
                ok = False
                bl[j] = 1
                bd[j] = 0
            walls = _or(walls, _bit(c))
            j += 1
        if flame_life[c] != 0:
            fc[f] = c
            # The observation shows flame life + 1: a cell showing f burns f-1 steps more.
            fs[f] = int(flame_life[c]) - 1
            f += 1
    pos_bit = _bit(pos)
    return (ok, rigid, wood, powerups, _andnot(walls, pos_bit), _andnot(enemies, pos_bit),
            bc, bl, bs, bd, nview, fc, fs, nflames)


@njit(cache=True, nogil=True)
def decide_cells(m, nb, board, life, strength_map, direction, flame_life, pos, ammo,
                 strength, mem, iw, uw):
    """The action for one observation given as flat per-cell arrays (the dict's ``board``,
    ``bomb_life``, ``bomb_blast_strength``, ``bomb_moving_direction``, ``flame_life``), its
    ``position`` as a cell, and its ``ammo`` and ``blast_strength``, by the agent whose
    memory is ``mem``; remembers ``pos`` there. Returns -1 for input that is not an
    observation of this game (see `_read_cells`)."""
    (ok, rigid, wood, powerups, blocked, enemies, bc, bl, bs, bd, nview, fc, fs,
     nflames) = _read_cells(nb, board, life, strength_map, direction, flame_life, pos,
                            mem[_MEM_ENEMIES], iw)
    if not ok:
        return -1
    action = _decide(m, nb, pos, rigid, wood, powerups, blocked, enemies, bc, bl, bs, bd,
                     nview, fc, fs, nflames, ammo, strength, mem, iw, uw)
    _remember(mem, pos)
    return action


@njit(cache=True, nogil=True)
def safe_cells(m, nb, board, life, strength_map, direction, flame_life, pos, ammo, strength,
               can_kick, iw, uw):
    """`env.safety.safe_actions` of the same per-cell arrays, as a bit set of actions (bit
    a: action a is safe); -1 for input that is not an observation of this game."""
    (ok, rigid, wood, powerups, blocked, enemies, bc, bl, bs, bd, nview, fc, fs,
     nflames) = _read_cells(nb, board, life, strength_map, direction, flame_life, pos, 0, iw)
    if not ok:
        return -1
    return _safe(m, nb, pos, rigid, wood, powerups, blocked, bc, bl, bs, bd, nview, fc, fs,
                 nflames, ammo, strength, can_kick, iw, uw)


@njit(cache=True, nogil=True)
def _safe(m, nb, pos, rigid, wood, powerups, blocked, bc, bl, bs, bd, nview, fc, fs, nflames,
          ammo, strength, can_kick, iw, uw):  # noqa: C901
    """The bit set of safe actions of a read view (`env.safety.safe_actions_of_view`)."""
    fire = uw[_U_FIRE:_U_FIRE + _HORIZON + 1]
    opened = uw[_U_OPENED:_U_OPENED + _HORIZON + 1]
    calm = uw[_U_CALM:_U_CALM + _HORIZON + 2]
    no_contest = uw[_U_NONE:_U_NONE + 1]
    paths = iw[_R_PATHS:]
    when = iw[_R_WHEN]
    done = iw[_R_DONE]
    ingroup = iw[_R_INGROUP]
    group = iw[_R_GROUP]
    survives = iw[_R_STATUS]
    lasts = iw[_R_LASTS]
    survives[:6] = 0
    lasts[:6] = 0
    on_bomb = False
    bomb_cells = (_U0, _U0)
    for j in range(nview):
        bomb_cells = _or(bomb_cells, _bit(bc[j]))
        if bc[j] == pos:
            on_bomb = True
    flame_cells = (_U0, _U0)
    for f in range(nflames):
        flame_cells = _or(flame_cells, _bit(fc[f]))
    dangerous = nview > 0 or nflames > 0
    horizon = 0
    opened1 = (_U0, _U0)
    if dangerous:
        horizon = _danger(m, nb, rigid, wood, powerups, bc, bl, bs, bd, nview, nview, fc, fs,
                          nflames, fire, opened, calm, paths, when, done, ingroup, group)
        opened1 = _row(opened, 1)
        flame_cells = _andnot(flame_cells, opened1)  # flames gone before the move: passable
    free = _andnot(_full(m), blocked)
    pos_bit = _bit(pos)
    stays = 0
    for a in range(5):
        target = _shift(pos_bit, a, m) if a != _STOP else pos_bit
        if a != _STOP and not _any(_and(target, _or(free, opened1))):
            if _any(_and(target, flame_cells)) or (_any(_and(target, bomb_cells)) and can_kick):
                continue  # deadly, or a kick this model does not plan: unsafe
            stays |= 1 << a  # edge, wall, wood, agent, bomb (no kick): the agent stays
            continue
        if not dangerous:  # nothing burns or will burn
            survives[a] = 1
            lasts[a] = 1 << 30
            continue
        st, _, la = _outlook(m, pos, blocked, fire, opened, calm, horizon, a, False, on_bomb,
                             no_contest, 0)
        if st >= 0:
            survives[a] = st == 1
            lasts[a] = la
    for a in range(5):
        if stays >> a & 1:
            survives[a] = survives[_STOP]
            lasts[a] = lasts[_STOP]
    if ammo > 0 and not on_bomb:
        bc[nview] = pos
        bl[nview] = _NEW_BOMB_LIFE
        bs[nview] = strength
        bd[nview] = 0
        horizon = _danger(m, nb, rigid, wood, powerups, bc, bl, bs, bd, nview, nview + 1, fc,
                          fs, nflames, fire, opened, calm, paths, when, done, ingroup, group)
        st, _, la = _outlook(m, pos, blocked, fire, opened, calm, horizon, _STOP, True, True,
                             no_contest, 0)
        survives[_LAY_BOMB] = st == 1
        lasts[_LAY_BOMB] = la
    else:  # no bomb to lay (or one is here already): the action is a stay
        survives[_LAY_BOMB] = survives[_STOP]
        lasts[_LAY_BOMB] = lasts[_STOP]
    mask = 0
    for a in range(6):
        if survives[a]:
            mask |= 1 << a
    if mask:
        return mask
    longest = lasts[0]
    for a in range(1, 6):
        longest = max(longest, lasts[a])
    for a in range(6):
        if lasts[a] == longest:
            mask |= 1 << a
    return mask


@njit(cache=True, nogil=True)
def _visible(view, n, me_pos, cell):
    return (view < 0 or (abs(cell // n - me_pos // n) <= view
                         and abs(cell % n - me_pos % n) <= view))


@njit(cache=True, nogil=True)
def _read_packed(cfg, nb, s, me, view, enemy_ids, iw):
    """`_read_cells` of what agent ``me``'s observation of packed state ``s`` shows, read
    straight from the packed vector (no per-cell maps): the same bitboards and the same
    sets of bombs and flames. Their order differs from the observation's (list order, not
    cell order), which `_danger` does not depend on: everything it builds is a union or a
    maximum over them. A cell's flame is the last one listed on it, as in the observation."""
    n = cfg[C_N]
    n2 = n * n
    b0, a0, bb0, f0 = cfg[C_BOARD], cfg[C_AGENT], cfg[C_BOMB], cfg[C_FLAME]
    pos = s[a0 + AGENT_FIELDS * me + AGENT_POSITION]
    rigid = (_U0, _U0)
    wood = (_U0, _U0)
    powerups = (_U0, _U0)
    walls = (_U0, _U0)
    enemies = (_U0, _U0)
    for c in range(n2):
        code = s[b0 + c] if _visible(view, n, pos, c) else _FOG
        if code == 0:
            continue
        b = _bit(c)
        if code == _RIGID:
            rigid = _or(rigid, b)
            walls = _or(walls, b)
        elif code == _WOOD:
            wood = _or(wood, b)
            walls = _or(walls, b)
        elif code == _EXTRA_BOMB or code == _INCR_RANGE or code == _KICK:
            powerups = _or(powerups, b)
        elif code == _BOMB or code == _FLAMES or code == _FOG:
            walls = _or(walls, b)
        elif _AGENT0 <= code < _AGENT0 + 4:
            walls = _or(walls, b)
            if enemy_ids >> (code - _AGENT0) & 1:
                enemies = _or(enemies, b)
    bc = iw[_R_BC]
    bl = iw[_R_BL]
    bs = iw[_R_BS]
    bd = iw[_R_BD]
    fc = iw[_R_FC]
    fs = iw[_R_FS]
    nview = 0
    for j in range(s[H_BOMBS]):
        o = bb0 + BOMB_FIELDS * j
        c = s[o + BOMB_POSITION]
        if _visible(view, n, pos, c):
            bc[nview] = c
            bl[nview] = s[o + BOMB_LIFE]
            bs[nview] = s[o + BOMB_BLAST_STRENGTH]
            bd[nview] = s[o + BOMB_DIRECTION]
            walls = _or(walls, _bit(c))
            nview += 1
    nflames = 0
    lit = (_U0, _U0)
    for k in range(s[H_FLAMES] - 1, -1, -1):
        o = f0 + FLAME_FIELDS * k
        c = s[o + FLAME_POSITION]
        if _visible(view, n, pos, c) and not _has(lit, c):
            lit = _or(lit, _bit(c))
            fc[nflames] = c
            # The observation shows life + 1 and the agent reads it as life: the same.
            fs[nflames] = s[o + FLAME_LIFE]
            nflames += 1
    pos_bit = _bit(pos)
    return (pos, rigid, wood, powerups, _andnot(walls, pos_bit), _andnot(enemies, pos_bit),
            bc, bl, bs, bd, nview, fc, fs, nflames)


@njit(cache=True, nogil=True)
def decide_packed(cfg, nb, m, s, mem, iw, uw):
    """The action on packed state ``s`` of the agent whose memory is ``mem``, on what its
    observation would show, without building the observation; ``iw`` and ``uw`` are the
    scratch of `new_scratch`."""
    me = mem[_MEM_ME]
    (pos, rigid, wood, powerups, blocked, enemies, bc, bl, bs, bd, nview, fc, fs,
     nflames) = _read_packed(cfg, nb, s, me, mem[_MEM_VIEW], mem[_MEM_ENEMIES], iw)
    me_at = cfg[C_AGENT] + AGENT_FIELDS * me
    action = _decide(m, nb, pos, rigid, wood, powerups, blocked, enemies, bc, bl, bs, bd,
                     nview, fc, fs, nflames, s[me_at + AGENT_AMMO],
                     s[me_at + AGENT_BLAST_STRENGTH], mem, iw, uw)
    _remember(mem, pos)
    return action


@njit(cache=True, nogil=True)
def safe_packed(cfg, nb, m, s, me, view, iw, uw):
    """`safe_cells` for agent ``me`` on packed state ``s`` (what its observation shows)."""
    (pos, rigid, wood, powerups, blocked, enemies, bc, bl, bs, bd, nview, fc, fs,
     nflames) = _read_packed(cfg, nb, s, me, view, 0, iw)
    me_at = cfg[C_AGENT] + AGENT_FIELDS * me
    return _safe(m, nb, pos, rigid, wood, powerups, blocked, bc, bl, bs, bd, nview, fc, fs,
                 nflames, s[me_at + AGENT_AMMO], s[me_at + AGENT_BLAST_STRENGTH],
                 s[me_at + AGENT_CAN_KICK] != 0, iw, uw)


@njit(cache=True, nogil=True)
def decide_seats(cfg, nb, m, s, memories, seats, nseats, actions, iw, uw):
    """`decide_packed` for the agents ``seats[:nseats]`` of one game in one call: agent
    ``i`` decides with memory row ``memories[i]`` and its action goes to ``actions[i]``."""
    for k in range(nseats):
        i = seats[k]
        actions[i] = decide_packed(cfg, nb, m, s, memories[i], iw, uw)


@lru_cache(maxsize=None)
def warm_up(config: GameConfig) -> None:
    """Load (or compile) the decision's code once per process and game, with one decision
    of a scratch agent on the game's first state and one through the dict path, so that
    the first real decision (and the time a runner counts in ``act``) does not pay it."""
    from ..board import new_game
    from ..observe import observe
    from .kernel import pack

    state = new_game(config, 0)
    n = config.board_size
    ints, bits = new_scratch(n)
    mem = new_memory(0, config, WARINESS, 1)
    lay = layout(config)
    decide_packed(lay.cfg, neighbors(n), board_masks(n), pack(state), mem, ints, bits)
    obs = observe(state, 0)
    decide_cells(board_masks(n), neighbors(n), obs["board"].ravel(), obs["bomb_life"].ravel(),
                 obs["bomb_blast_strength"].ravel(), obs["bomb_moving_direction"].ravel(),
                 obs["flame_life"].ravel(), 0, 1, 2, mem, ints, bits)


@lru_cache(maxsize=None)
def neighbors(n: int) -> np.ndarray:
    """The kernel's neighbour table for an n x n board (`env.kernel.Layout.neighbors`,
    the same dtype, so that both paths run one compiled specialisation)."""
    nb = np.full((n * n, 5), -1, dtype=np.int32)
    for cell in range(n * n):
        r, c = divmod(cell, n)
        nb[cell] = (cell, cell - n if r > 0 else -1, cell + n if r < n - 1 else -1,
                    cell - 1 if c > 0 else -1, cell + 1 if c < n - 1 else -1)
    nb.setflags(write=False)
    return nb
