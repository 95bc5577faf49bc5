"""Observations and feature planes straight from the kernel's packed state.

`env.observe.observe` (the observation dict) and `env.features.FeatureEncoder` (the 28
planes and the tracking of the other agents' abilities) are the readable references. A worker
steps its games with the compiled kernel (`env.compiled.kernel.step_inplace`) and needs the learner's
planes after every step; going through ``unpack`` -> `State` -> `observe` -> `encode` costs
tens of microseconds per frame, almost all of it Python. This module does the same work in one
compiled call over the packed vector, writing the planes into the caller's array (a row of
the worker's batch tensor), and keeps the encoder's tracking state in a small integer array.
`tests/test_kernel_obs.py` holds it to the references on thousands of states of random games
of every config (fog included): identical planes, identical tracked abilities.

`observe_into` fills the arrays of every agent's observation dict in one call as well
(`PommermanEnv` builds its dicts around them).
"""
from __future__ import annotations

import numpy as np

from ..config import GameConfig
from ..constants import (AGENT0, DEFAULT_BLAST_STRENGTH, DEFAULT_BOMB_LIFE, EXTRA_BOMB, FOG,
                        INCR_RANGE, KICK, MAX_AMMO)
from ..features import (AMMO_SCALE, DIRECTION_SCALE, FLAME_SCALE, LIFE_SCALE, NUM_PLANES,
                       P_RECENT, STRENGTH_SCALE, RecentCells, agent_order, plane_count)
from .kernel import (AGENT_ALIVE, AGENT_AMMO, AGENT_BLAST_STRENGTH, AGENT_CAN_KICK,
                     AGENT_FIELDS, AGENT_POSITION, BOMB_BLAST_STRENGTH, BOMB_DIRECTION,
                     BOMB_FIELDS, BOMB_LIFE, BOMB_POSITION, C_AGENT, C_AGENTS, C_BLAST_CAP,
                     C_BOARD, C_BOMB, C_FLAME, C_N, C_SIZE, FLAME_FIELDS, FLAME_LIFE,
                     FLAME_POSITION, H_BOMBS, H_FLAMES, H_STEP, layout, njit)

CACHE_DEPENDS = ("env/compiled/kernel.py", "env/constants.py", "env/features.py")
"""Compiled against the kernel's functions and constants: a change there must recompile
here (`env.compiled.jit_cache`)."""

# The packed layout's record fields, under the short names this module reads them by.
_A_POS, _A_ALIVE, _A_AMMO, _A_STRENGTH, _A_KICK = (AGENT_POSITION, AGENT_ALIVE, AGENT_AMMO,
                                                   AGENT_BLAST_STRENGTH, AGENT_CAN_KICK)
_A_FIELDS = AGENT_FIELDS
_B_POS, _B_LIFE, _B_STRENGTH, _B_DIR = (BOMB_POSITION, BOMB_LIFE, BOMB_BLAST_STRENGTH,
                                        BOMB_DIRECTION)
_B_FIELDS = BOMB_FIELDS
_F_POS, _F_LIFE = FLAME_POSITION, FLAME_LIFE
_F_FIELDS = FLAME_FIELDS

_FOG, _AGENT0 = FOG, AGENT0
_EXTRA_BOMB, _INCR_RANGE, _KICK = EXTRA_BOMB, INCR_RANGE, KICK
_MAX_AMMO, _BOMB_LIFE, _STRENGTH0 = MAX_AMMO, DEFAULT_BOMB_LIFE, DEFAULT_BLAST_STRENGTH
# Board codes of one-hot planes 0-7 (env.features), plane index by code, -1 for none.
_PLANE_OF_CODE = np.full(256, -1, dtype=np.int64)
for _plane, _code in enumerate((0, 1, 2, 3, 4, 6, 7, 8)):
    _PLANE_OF_CODE[_code] = _plane
_PLANE_OF_CODE.setflags(write=False)
_INV_STRENGTH = np.float32(1.0 / STRENGTH_SCALE)
_INV_LIFE = np.float32(1.0 / LIFE_SCALE)
_INV_DIRECTION = np.float32(1.0 / DIRECTION_SCALE)
_INV_FLAME = np.float32(1.0 / FLAME_SCALE)
_AMMO_SCALE, _STRENGTH_SCALE = AMMO_SCALE, STRENGTH_SCALE

# Tracker layout (one int64 vector per observer): abilities, bookkeeping, then the tracked
# bombs (cell, life, direction, owner) and the previous observed board.
T_AMMO, T_STRENGTH, T_KICK = 0, 4, 8
T_NBOMBS, T_PREV_STEP, T_HAS_PREV, T_ME, T_ORDER, T_VIEW = 12, 13, 14, 15, 16, 20
T_HEADER = 24
T_BOMB_FIELDS = 4


class PlaneEncoder:
    """`FeatureEncoder` over packed states: ``encode(s, out)`` writes the observer's 28
    planes of packed state ``s`` into ``out`` (float32 ``[28, n, n]``) and updates the
    tracking, exactly as ``FeatureEncoder.encode(observe(unpack(s), agent_id), out)``.
    ``reset(agent_id)`` starts a new episode, possibly as another agent. With
    ``recent_cells``, plane 28 too (``out`` is then ``[29, n, n]``): the same `RecentCells`
    as the reference's, fed from the packed state (a few cells a step: no compiled twin)."""

    def __init__(self, config: GameConfig, agent_id: int = 0, recent_cells: bool = False
                 ) -> None:
        self.config = config
        self.planes = plane_count(recent_cells)
        self.recent = RecentCells() if recent_cells else None
        self.layout = layout(config)
        n2 = config.board_size ** 2
        # Bombs lie on distinct cells, and the tracker keeps only out-of-view ones besides
        # those seen, so twice the cells bounds what it can hold.
        self.capacity = 2 * n2
        self.track = np.zeros(T_HEADER + T_BOMB_FIELDS * self.capacity + n2, dtype=np.int64)
        self.work = np.zeros(9 * n2 + T_BOMB_FIELDS * self.capacity + 8, dtype=np.int64)
        self.reset(agent_id)

    def reset(self, agent_id: int) -> None:
        cfg = self.config
        if not 0 <= agent_id < cfg.num_agents:
            raise ValueError(f"agent_id {agent_id} is not an agent of {cfg.name}")
        t = self.track
        t[:T_HEADER] = 0
        t[T_AMMO:T_AMMO + 4] = 1
        t[T_STRENGTH:T_STRENGTH + 4] = _STRENGTH0
        t[T_PREV_STEP] = -1
        t[T_ME] = agent_id
        order = agent_order(cfg, agent_id)
        t[T_ORDER:T_ORDER + 4] = -1
        t[T_ORDER:T_ORDER + len(order)] = order
        t[T_VIEW] = -1 if cfg.view_size is None else cfg.view_size
        if self.recent is not None:
            self.recent.reset()

    @property
    def agent_id(self) -> int:
        return int(self.track[T_ME])

    def abilities(self) -> tuple[list[int], list[int], list[bool]]:
        """The tracked ``(ammo, blast_strength, can_kick)`` of every agent, as
        `FeatureEncoder` keeps them."""
        k = self.config.num_agents
        t = self.track
        return (t[T_AMMO:T_AMMO + k].tolist(), t[T_STRENGTH:T_STRENGTH + k].tolist(),
                [bool(x) for x in t[T_KICK:T_KICK + k]])

    def encode(self, s: np.ndarray, out: np.ndarray) -> np.ndarray:
        if out.shape[0] != self.planes:
            raise ValueError(f"out must have {self.planes} planes, got {out.shape[0]}")
        planes_inplace(self.layout.cfg, s, self.track, self.work, _PLANE_OF_CODE,
                       out[:NUM_PLANES])
        if self.recent is not None:
            record = self.layout.cfg[C_AGENT] + _A_FIELDS * int(self.track[T_ME])
            alive = s[record + _A_ALIVE] != 0
            self.recent.update(int(s[H_STEP]), int(s[record + _A_POS]) if alive else -1,
                               out[P_RECENT])
        return out


@njit(cache=True, nogil=True)
def _visible(view, n, me_pos, cell):
    if view < 0:
        return True
    return (abs(cell // n - me_pos // n) <= view) and (abs(cell % n - me_pos % n) <= view)


@njit(cache=True, nogil=True)
def planes_inplace(cfg, s, track, work, plane_of_code, out):  # noqa: C901
    """`FeatureEncoder.encode` of `observe` of the packed state ``s`` (see `PlaneEncoder`)."""
    n = cfg[C_N]
    n2 = n * n
    num_agents = cfg[C_AGENTS]
    B0, A0, BB0, F0 = cfg[C_BOARD], cfg[C_AGENT], cfg[C_BOMB], cfg[C_FLAME]
    me = track[T_ME]
    view = track[T_VIEW]
    cap = (track.shape[0] - T_HEADER - n2) // T_BOMB_FIELDS
    prev_board = track[T_HEADER + T_BOMB_FIELDS * cap:]
    bombs = track[T_HEADER:T_HEADER + T_BOMB_FIELDS * cap]
    obs = work[0:n2]
    life = work[n2:2 * n2]
    strength = work[2 * n2:3 * n2]
    direction = work[3 * n2:4 * n2]
    flame = work[4 * n2:5 * n2]
    seen = work[5 * n2:9 * n2]  # rows of (cell, life, strength, direction)
    kept = work[9 * n2:9 * n2 + T_BOMB_FIELDS * cap]
    where = work[9 * n2 + T_BOMB_FIELDS * cap:9 * n2 + T_BOMB_FIELDS * cap + 4]
    me_pos = s[A0 + _A_FIELDS * me + _A_POS]

    # The observation: board (fogged outside the view), bomb and flame maps of visible cells.
    for c in range(n2):
        code = s[B0 + c]
        if view >= 0 and not _visible(view, n, me_pos, c):
            code = _FOG
        obs[c] = code
        life[c] = 0
        strength[c] = 0
        direction[c] = 0
        flame[c] = 0
    for b in range(s[H_BOMBS]):
        o = BB0 + _B_FIELDS * b
        c = s[o + _B_POS]
        if view >= 0 and not _visible(view, n, me_pos, c):
            continue
        strength[c] = s[o + _B_STRENGTH]
        life[c] = s[o + _B_LIFE]
        direction[c] = s[o + _B_DIR]
    for f in range(s[H_FLAMES]):
        o = F0 + _F_FIELDS * f
        c = s[o + _F_POS]
        if view >= 0 and not _visible(view, n, me_pos, c):
            continue
        flame[c] = s[o + _F_LIFE] + 1  # later flames on a cell overwrite earlier ones

    # Agents visible on the observed board (first cell holding each code).
    for aid in range(4):
        where[aid] = -1
    for c in range(n2):
        aid = obs[c] - _AGENT0
        if 0 <= aid < num_agents and where[aid] < 0:
            where[aid] = c

    # Tracking (FeatureEncoder._track).
    step = s[H_STEP]
    prev_step = track[T_PREV_STEP]
    if prev_step >= 0 and step < prev_step:
        # A new episode without reset: start over (abilities back to their defaults).
        for i in range(4):
            track[T_AMMO + i] = 1
            track[T_STRENGTH + i] = _STRENGTH0
            track[T_KICK + i] = 0
        track[T_NBOMBS] = 0
        track[T_HAS_PREV] = 0
        prev_step = -1
    if not (prev_step >= 0 and step == prev_step):
        gap = 1 if prev_step < 0 else step - prev_step
        blast_cap = cfg[C_BLAST_CAP]
        if track[T_HAS_PREV]:
            for aid in range(num_agents):
                c = where[aid]
                if c < 0 or aid == me:
                    continue
                code = prev_board[c]
                if code == _EXTRA_BOMB:
                    track[T_AMMO + aid] = min(track[T_AMMO + aid] + 1, _MAX_AMMO)
                elif code == _INCR_RANGE:
                    track[T_STRENGTH + aid] = min(track[T_STRENGTH + aid] + 1, blast_cap)
                elif code == _KICK:
                    track[T_KICK + aid] = 1
        nseen = 0
        for c in range(n2):
            if life[c] != 0:
                seen[4 * nseen] = c
                seen[4 * nseen + 1] = life[c]
                seen[4 * nseen + 2] = strength[c]
                seen[4 * nseen + 3] = direction[c]
                nseen += 1
        nb = track[T_NBOMBS]
        if nseen > 0 or nb > 0:
            # `taken` marks reuse the seen rows' cell field: -1 once matched.
            nkept = 0
            for i in range(nb):
                bc, bl, bd, bo = bombs[4 * i], bombs[4 * i + 1], bombs[4 * i + 2], \
                    bombs[4 * i + 3]
                want = bl - gap
                br, bcc = bc // n, bc % n
                best, best_dist = -1, gap + 1
                for j in range(nseen):
                    c = seen[4 * j]
                    if c < 0 or seen[4 * j + 1] != want:
                        continue
                    dist = abs(c // n - br) + abs(c % n - bcc)
                    if dist < best_dist:
                        best, best_dist = j, dist
                if best >= 0:
                    c, l, d = seen[4 * best], seen[4 * best + 1], seen[4 * best + 3]
                    seen[4 * best] = -1 - c  # taken (the cell stays recoverable)
                    if gap == 1 and bd == 0 and d != 0:
                        kicker = -1
                        for aid in range(num_agents):
                            if where[aid] == bc:
                                kicker = aid
                                break
                        if kicker >= 0 and kicker != me:
                            track[T_KICK + kicker] = 1
                    kept[4 * nkept] = c
                    kept[4 * nkept + 1] = l
                    kept[4 * nkept + 2] = d
                    kept[4 * nkept + 3] = bo
                    nkept += 1
                elif want > 0 and obs[bc] == _FOG:
                    # Out of view: assume it keeps ticking where it was last seen.
                    kept[4 * nkept] = bc
                    kept[4 * nkept + 1] = want
                    kept[4 * nkept + 2] = bd
                    kept[4 * nkept + 3] = bo
                    nkept += 1
                elif bo >= 0 and bo != me:
                    track[T_AMMO + bo] = min(track[T_AMMO + bo] + 1, _MAX_AMMO)
            for j in range(nseen):
                c = seen[4 * j]
                if c < 0:
                    continue
                l, st, d = seen[4 * j + 1], seen[4 * j + 2], seen[4 * j + 3]
                owner = -1
                aid = obs[c] - _AGENT0
                if l == _BOMB_LIFE and 0 <= aid < num_agents:
                    owner = aid
                    if aid != me:
                        track[T_AMMO + aid] = max(track[T_AMMO + aid] - 1, 0)
                        track[T_STRENGTH + aid] = st
                if nkept < cap:
                    kept[4 * nkept] = c
                    kept[4 * nkept + 1] = l
                    kept[4 * nkept + 2] = d
                    kept[4 * nkept + 3] = owner
                    nkept += 1
            for i in range(4 * nkept):
                bombs[i] = kept[i]
            track[T_NBOMBS] = nkept
        for c in range(n2):
            prev_board[c] = obs[c]
        track[T_HAS_PREV] = 1
        track[T_PREV_STEP] = step

    # The planes (FeatureEncoder._planes).
    for p in range(NUM_PLANES):
        for r in range(n):
            for c in range(n):
                out[p, r, c] = 0.0
    for c in range(n2):
        r, cc = c // n, c % n
        plane = plane_of_code[obs[c]]
        if plane >= 0 and plane != 3:
            out[plane, r, cc] = 1.0
        if life[c] != 0:
            out[3, r, cc] = 1.0 if life[c] > 0 else -1.0
        out[12, r, cc] = np.float32(strength[c]) * _INV_STRENGTH
        out[13, r, cc] = np.float32(life[c]) * _INV_LIFE
        out[14, r, cc] = np.float32(direction[c]) * _INV_DIRECTION
        out[15, r, cc] = np.float32(flame[c]) * _INV_FLAME
    for slot in range(4):
        aid = track[T_ORDER + slot]
        if aid < 0 or s[A0 + _A_FIELDS * aid + _A_ALIVE] == 0:
            continue
        if aid == me:
            pos = me_pos
            a = s[A0 + _A_FIELDS * aid + _A_AMMO]
            st = s[A0 + _A_FIELDS * aid + _A_STRENGTH]
            k = s[A0 + _A_FIELDS * aid + _A_KICK]
        else:
            pos = where[aid]
            a, st, k = track[T_AMMO + aid], track[T_STRENGTH + aid], track[T_KICK + aid]
        if pos >= 0:
            out[8 + slot, pos // n, pos % n] = 1.0
        va = np.float32(a / _AMMO_SCALE)
        vs = np.float32(st / _STRENGTH_SCALE)
        vk = np.float32(1.0 if k != 0 else 0.0)
        for r in range(n):
            for c in range(n):
                out[16 + 3 * slot, r, c] = va
                out[17 + 3 * slot, r, c] = vs
                out[18 + 3 * slot, r, c] = vk



@njit(cache=True, nogil=True)
def state_planes_into(cfg, states, rows, count, track, work, plane_of_code, out):
    """The 28 planes of the observer ``track[T_ME]`` of each packed state ``states[rows[j]]``
    (j < ``count``) into ``out[j]``, with every agent's *true* abilities: what
    `FeatureEncoder.encode_state` writes, for a planner's simulated states. ``track`` is
    scratch laid out as `PlaneEncoder`'s (its abilities are overwritten per state, and its
    step mark is set to the state's own so that no tracking runs)."""
    num_agents = cfg[C_AGENTS]
    A0 = cfg[C_AGENT]
    for j in range(count):
        s = states[rows[j]]
        for i in range(num_agents):
            a = A0 + _A_FIELDS * i
            track[T_AMMO + i] = s[a + _A_AMMO]
            track[T_STRENGTH + i] = s[a + _A_STRENGTH]
            track[T_KICK + i] = s[a + _A_KICK]
        track[T_PREV_STEP] = s[H_STEP]
        track[T_HAS_PREV] = 1
        planes_inplace(cfg, s, track, work, plane_of_code, out[j])


class StatePlanes:
    """`FeatureEncoder.encode_state` over many packed states in one compiled call: the
    observer's 28 planes with every agent's true abilities (a planner's rollouts, which know
    the state and have no episode to track). Holds its own scratch."""

    def __init__(self, config: GameConfig, agent_id: int) -> None:
        self._encoder = PlaneEncoder(config, agent_id)
        self._cfg = self._encoder.layout.cfg

    def encode_rows(self, states: np.ndarray, rows: np.ndarray, count: int,
                    out: np.ndarray) -> np.ndarray:
        """Planes of ``states[rows[:count]]`` (int32 ``[W, size]`` packed states) into
        ``out[:count]`` (float32 ``[>= count, 28, n, n]``); returns ``out[:count]``."""
        n = self._encoder.config.board_size
        if (out.ndim != 4 or out.shape[0] < count or out.shape[1:] != (NUM_PLANES, n, n)
                or out.dtype != np.float32):
            raise ValueError(f"out must be float32 [>= {count}, {NUM_PLANES}, {n}, {n}], got "
                             f"{out.dtype} {out.shape}")
        # The kernel does not check bounds: the states' width and the rows are checked here.
        if (states.ndim != 2 or states.shape[1] != self._cfg[C_SIZE]
                or states.dtype != np.int32):
            raise ValueError(f"states must be int32 [W, {self._cfg[C_SIZE]}] packed states, "
                             f"got {states.dtype} {states.shape}")
        if count > len(rows) or (count and not 0 <= rows[:count].min() <= rows[:count].max()
                                 < len(states)):
            raise ValueError(f"rows must hold {count} indices into {len(states)} states")
        enc = self._encoder
        state_planes_into(self._cfg, states, rows, count, enc.track, enc.work, _PLANE_OF_CODE,
                          out)
        return out[:count]


# ----------------------------------------------------------------------------------------
# Every agent's observation arrays (`env.observe.observe`), for `PommermanEnv`


@njit(cache=True, nogil=True)
def observe_into(cfg, s, view, boards, maps):
    """Fill, for every agent i, ``boards[i]`` (uint8 n x n, fog outside a ``view`` >= 0
    window) and ``maps[i]`` (float64: bomb blast strength, bomb life, bomb moving direction,
    flame life shown as life + 1), as `env.observe.observe` computes them."""
    n = cfg[C_N]
    n2 = n * n
    num_agents = cfg[C_AGENTS]
    B0, A0, BB0, F0 = cfg[C_BOARD], cfg[C_AGENT], cfg[C_BOMB], cfg[C_FLAME]
    for i in range(num_agents):
        pos = s[A0 + _A_FIELDS * i + _A_POS]
        for c in range(n2):
            r, cc = c // n, c % n
            code = s[B0 + c]
            if view >= 0 and not _visible(view, n, pos, c):
                code = _FOG
            boards[i, r, cc] = code
            maps[i, 0, r, cc] = 0.0
            maps[i, 1, r, cc] = 0.0
            maps[i, 2, r, cc] = 0.0
            maps[i, 3, r, cc] = 0.0
        for b in range(s[H_BOMBS]):
            o = BB0 + _B_FIELDS * b
            c = s[o + _B_POS]
            if view >= 0 and not _visible(view, n, pos, c):
                continue
            r, cc = c // n, c % n
            maps[i, 0, r, cc] = s[o + _B_STRENGTH]
            maps[i, 1, r, cc] = s[o + _B_LIFE]
            maps[i, 2, r, cc] = s[o + _B_DIR]
        for f in range(s[H_FLAMES]):
            o = F0 + _F_FIELDS * f
            c = s[o + _F_POS]
            if view >= 0 and not _visible(view, n, pos, c):
                continue
            maps[i, 3, c // n, c % n] = s[o + _F_LIFE] + 1


__all__ = ["PlaneEncoder", "StatePlanes", "observe_into", "planes_inplace", "state_planes_into"]
