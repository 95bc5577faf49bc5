"""The network's 28 feature planes, computed from one agent's observation dict.

Layout (``[28, n, n]`` float32, relative to the observing agent: the paper's walls, wood,
power-ups, agents, bombs, flames and per-agent abilities), with the scaling of every plane:

=======  =====================================================  ==========================
planes   content                                                scaling
=======  =====================================================  ==========================
0-7      one-hot board: passage, rigid, wood, bomb, flames,     0 / 1
         extra-bomb, incr-range, kick
8-11     agent positions: self, then the others (see below)     1 at the agent's cell
12       bomb blast strength at bomb cells                      strength / 10
13       bomb life at bomb cells (1..9)                         life / 9
14       bomb moving direction at bomb cells (0, or 1..4)       direction / 4
15       flame remaining life as observed (3, 2, 1)             flame_life / 3
16-27    per agent (order of 8-11): ammo, blast strength,       ammo / 10, strength / 10,
         can_kick, each as a constant plane                     can_kick 0 / 1
28       optional (``recent_cells``): the observer's cells at   1 for the last, then
         its last 6 steps before this one (`RecentCells`)       5/6 ... 1/6 by age
=======  =====================================================  ==========================

Plane 28 is off by default (28 planes, the paper's input). It carries the one thing a
history-free encoding cannot show and a memory-driven teacher uses: where the observer just
was. The rule-based agent wanders "to a safe cell not among its last 6", so a network that
imitates it on the 28 planes alone sees the same board at both ends of a corridor and learns
to walk back and forth between them. With the plane it can tell which way it came.

The divisors are the game's caps (ammo and blast strength are at most 10; a bomb shows a
life of at most 9; flames show at most 3), so every value lies in [0, 1].

Agent order: self first, then the teammate (team games), then the remaining agents in
increasing id. Absent agents (dead, not in this config, or hidden by fog) have an empty
position plane; dead agents and the slots a 2-agent config does not use also have zero
ability planes. An agent hidden by fog keeps its last tracked abilities.

Plane 3 (bomb) comes from the bomb maps, not the board, so that a bomb under the agent that
just laid it (the board shows the agent there) is still marked. Agents' cells are 0 in
planes 0-7 (they are in 8-11). Fog: fogged cells (board code 5) are 0 in every one-hot
plane, and the observation's bomb and flame maps are already 0 there.

Abilities of the other agents are not in the observation; `FeatureEncoder` tracks them
from successive observations, starting from 1 / 2 / False:

* an agent that steps onto a cell that showed a power-up on the previous board picks it up
  (extra-bomb: ammo + 1, incr-range: strength + 1 up to the config's cap, kick);
* a new bomb with life 9 under an agent was laid by it: its ammo drops by 1 (never below 0,
  which also corrects a missed extra-bomb), and its blast strength is set to the bomb's;
* a tracked bomb that disappears has exploded and gives its owner its ammo back;
* a still bomb that starts moving while an agent now stands on its old cell was kicked by
  that agent, which therefore can kick.

What it cannot see: a power-up revealed and taken in the same step (the previous board
showed flames there), and anything out of a fogged view. The self-agent's own abilities
always come from the observation.
"""
from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from .config import GameConfig, get_config
from .observe import observe
from .state import State
from .constants import (AGENT0, BOMB, DEFAULT_BLAST_STRENGTH, DEFAULT_BOMB_LIFE, EXTRA_BOMB,
                        FLAMES, FOG, INCR_RANGE, KICK, MAX_AMMO, PASSAGE, RIGID,
                        RULE_RECENT_LENGTH, WOOD)

NUM_PLANES = 28
"""The planes of the paper's input; `plane_count` adds the optional recent-cells plane."""
RECENT_CELLS = RULE_RECENT_LENGTH
"""Steps of the observer's own history in plane 28: as many as the rule-based agent avoids."""
P_RECENT = NUM_PLANES
MAX_AGENTS = 4
# Scaling divisors (see the module docstring).
AMMO_SCALE = float(MAX_AMMO)
STRENGTH_SCALE = 10.0
LIFE_SCALE = float(DEFAULT_BOMB_LIFE)
DIRECTION_SCALE = 4.0
FLAME_SCALE = 3.0

P_BOMB, P_AGENTS, P_STRENGTH, P_LIFE, P_DIRECTION, P_FLAME, P_ABILITIES = 3, 8, 12, 13, 14, 15, 16
_MAP_SCALE = np.array([1 / STRENGTH_SCALE, 1 / LIFE_SCALE, 1 / DIRECTION_SCALE, 1 / FLAME_SCALE],
                      dtype=np.float32)[:, None, None]

_ONE_HOT_CODES = (PASSAGE, RIGID, WOOD, BOMB, FLAMES, EXTRA_BOMB, INCR_RANGE, KICK)
# _ONE_HOT[:, board] gives planes 0-7 in one gather: column `code` is the one-hot of `code`
# (all zero for fog, the dummy and the agent codes).
_ONE_HOT = np.zeros((len(_ONE_HOT_CODES), 256), dtype=np.float32)
for _plane, _code in enumerate(_ONE_HOT_CODES):
    _ONE_HOT[_plane, _code] = 1.0


def plane_count(recent_cells: bool = False) -> int:
    """Input planes of an encoding with or without the recent-cells plane (pure)."""
    return NUM_PLANES + (1 if recent_cells else 0)


class RecentCells:
    """The observer's cells at its last `RECENT_CELLS` steps before the current one, for
    plane 28. Fed once or more per step with ``see(step, cell)`` (the step count of the
    state observed and the observer's cell there); a call with the same step again changes
    nothing, a later step moves the previous cell into the history, an earlier step (a new
    game without `reset`) starts over. So it may be fed every time a state is encoded,
    twice for one state included (a segment's bootstrap state is its next segment's first),
    and the history is the cells of the steps it saw, as the rule-based agent remembers the
    cells where it acted."""

    def __init__(self) -> None:
        self._cells: deque[int] = deque(maxlen=RECENT_CELLS)
        self.reset()

    def reset(self) -> None:
        self._cells.clear()
        self._step = -1
        self._cell = -1

    def see(self, step: int, cell: int) -> None:
        """The observer stands on ``cell`` (-1: not on the board) at step ``step``."""
        if step < self._step:
            self.reset()
        elif step > self._step and self._cell >= 0:
            self._cells.append(self._cell)
        self._step, self._cell = step, cell

    def update(self, step: int, cell: int, plane: np.ndarray) -> np.ndarray:
        """`see` then `paint`: what an encoder does with every state it encodes."""
        self.see(step, cell)
        return self.paint(plane)

    def history(self) -> list[int]:
        """The remembered cells, the most recent first (a cell may repeat)."""
        return list(reversed(self._cells))

    def paint(self, plane: np.ndarray) -> np.ndarray:
        """Write the history into ``plane`` ([n, n], any strides): a cell the observer left
        ``age`` steps ago (1 = the last step) holds ``(RECENT_CELLS + 1 - age) /
        RECENT_CELLS``, its most recent visit when it was there more than once; 0 elsewhere."""
        plane[...] = 0.0
        n = plane.shape[1]
        for age, cell in enumerate(reversed(self._cells), 1):
            r, c = divmod(cell, n)
            if plane[r, c] == 0.0:
                plane[r, c] = (RECENT_CELLS + 1 - age) / RECENT_CELLS
        return plane


def agent_order(config: GameConfig, agent_id: int) -> list[int]:
    """Agent ids in the order of planes 8-11: self, teammate(s), then the rest by id."""
    team = config.team_of(agent_id)
    mates = [i for i in team if i != agent_id]
    rest = [i for i in range(config.num_agents) if i != agent_id and i not in mates]
    return [agent_id, *mates, *rest]


class _TrackedBomb:
    __slots__ = ("cell", "life", "direction", "owner")

    def __init__(self, cell: int, life: int, direction: int, owner: int) -> None:
        self.cell = cell
        self.life = life
        self.direction = direction
        self.owner = owner  # -1 when not known (a bomb first seen when it came into view)


class FeatureEncoder:
    """Encodes one agent's observations into the 28 planes (29 with ``recent_cells``: its
    own last cells, `RecentCells`), tracking the other agents' abilities across an
    episode. Call `reset` at every new episode and `encode` on every
    observation of that episode, in order (skipped steps are tolerated; repeating an
    observation is harmless).

    With a full view the tracking is exact but for one event no observation shows: a
    power-up hidden under wood is revealed when its flames die at the start of a step, and
    an agent that steps onto that cell in the same step takes it unseen (the cell shows
    flames before and the agent after). Its tracked abilities are then lower bounds, put
    right by the next evidence: a bomb it lays shows its strength, one bomb more than its
    tracked ammo raises that, a kick shows the ability (`tests/test_features.py`)."""

    def __init__(self, config: str | GameConfig, agent_id: int, recent_cells: bool = False
                 ) -> None:
        self.config = get_config(config)
        if not 0 <= agent_id < self.config.num_agents:
            raise ValueError(f"agent_id {agent_id} is not an agent of {self.config.name}")
        self.agent_id = agent_id
        self.order = agent_order(self.config, agent_id)
        n = self.config.board_size
        self._n = n
        self._shape = (plane_count(recent_cells), n, n)
        self.recent = RecentCells() if recent_cells else None
        self.reset()

    def reset(self) -> None:
        """Forget the previous episode: every agent back to ammo 1, strength 2, no kick."""
        k = self.config.num_agents
        self.ammo = [1] * k
        self.blast_strength = [DEFAULT_BLAST_STRENGTH] * k
        self.can_kick = [False] * k
        self._bombs: list[_TrackedBomb] = []
        self._prev_board: bytes | None = None
        self._prev_step: int | None = None
        self._where: dict[int, int] = {}
        if self.recent is not None:
            self.recent.reset()

    # -- tracking ---------------------------------------------------------------------

    def _track(self, obs: dict[str, Any], board: np.ndarray) -> None:
        step = int(obs["step_count"])
        if self._prev_step is not None and step < self._prev_step:
            # A new episode without reset(): start over rather than mix two games.
            self.reset()
        if self._prev_step is not None and step == self._prev_step:
            return
        gap = 1 if self._prev_step is None else step - self._prev_step
        n = self._n
        # The board as bytes: finding a code in bytes is much cheaper than a numpy search
        # on an 11x11 array, and this runs every step of every worker.
        flat = board.tobytes()
        cap = self.config.blast_cap
        me = self.agent_id

        # Agents visible on the board this step: id -> cell.
        where = {}
        for aid in range(self.config.num_agents):
            cell = flat.find(AGENT0 + aid)
            if cell >= 0:
                where[aid] = cell
        self._where = where

        # Pick-ups, from the previous board (an item revealed and taken within one step is
        # on no board: see the class docstring).
        prev = self._prev_board
        if prev is not None:
            for aid, cell in where.items():
                if aid == me:
                    continue
                code = prev[cell]
                if code == EXTRA_BOMB:
                    self.ammo[aid] = min(self.ammo[aid] + 1, MAX_AMMO)
                elif code == INCR_RANGE:
                    self.blast_strength[aid] = min(self.blast_strength[aid] + 1, cap)
                elif code == KICK:
                    self.can_kick[aid] = True

        # Bombs now visible: match tracked bombs (same life minus the gap, within `gap`
        # cells, since a bomb moves at most one cell a step), the rest are new.
        life_flat = obs["bomb_life"].reshape(-1)
        cells = np.flatnonzero(life_flat)
        if not cells.size and not self._bombs:
            self._prev_board = flat
            self._prev_step = step
            return
        seen = list(zip(cells.tolist(), life_flat[cells].astype(int).tolist(),
                        obs["bomb_blast_strength"].reshape(-1)[cells].astype(int).tolist(),
                        obs["bomb_moving_direction"].reshape(-1)[cells].astype(int).tolist()))
        taken = [False] * len(seen)
        kept: list[_TrackedBomb] = []
        for b in self._bombs:
            want = b.life - gap
            br, bc = divmod(b.cell, n)
            best, best_dist = -1, gap + 1
            for i, (c, l, _, _) in enumerate(seen):
                if taken[i] or l != want:
                    continue
                r, cc = divmod(c, n)
                dist = abs(r - br) + abs(cc - bc)
                if dist < best_dist:
                    best, best_dist = i, dist
            if best >= 0:
                taken[best] = True
                c, l, _, d = seen[best]
                if gap == 1 and b.direction == 0 and d != 0:
                    kicker = next((a for a, cell in where.items() if cell == b.cell), None)
                    if kicker is not None and kicker != me:
                        self.can_kick[kicker] = True
                b.cell, b.life, b.direction = c, l, d
                kept.append(b)
            elif want > 0 and flat[b.cell] == FOG:
                # Out of view: assume it keeps ticking where it was last seen.
                b.life = want
                kept.append(b)
            elif b.owner >= 0 and b.owner != me:
                self.ammo[b.owner] = min(self.ammo[b.owner] + 1, MAX_AMMO)
        for i, (c, l, s, d) in enumerate(seen):
            if taken[i]:
                continue
            owner = -1
            aid = flat[c] - AGENT0
            if l == DEFAULT_BOMB_LIFE and 0 <= aid < self.config.num_agents:
                owner = aid
                if aid != me:
                    self.ammo[aid] = max(self.ammo[aid] - 1, 0)
                    self.blast_strength[aid] = s
            kept.append(_TrackedBomb(c, l, d, owner))
        self._bombs = kept
        self._prev_board = flat
        self._prev_step = step

    # -- encoding ---------------------------------------------------------------------

    def encode(self, observation: dict[str, Any], out: np.ndarray | None = None) -> np.ndarray:
        """The ``[28, n, n]`` float32 planes of ``observation`` (written into ``out`` when
        given, which must have that shape and dtype); also updates the ability tracking."""
        out = self._check(observation, out)
        self._track(observation, observation["board"])
        self._planes(observation, out, self.ammo, self.blast_strength, self.can_kick,
                     self._where)
        if self.recent is not None:
            alive = AGENT0 + self.agent_id in observation["alive"]
            r, c = observation["position"]
            self.recent.update(int(observation["step_count"]),
                               int(r) * self._n + int(c) if alive else -1, out[P_RECENT])
        return out

    def encode_state(self, state: State, out: np.ndarray | None = None) -> np.ndarray:
        """The planes of this agent's observation of ``state``, with every agent's *true*
        abilities (for planners, which know the state). Leaves the tracking untouched. Not
        with ``recent_cells``: a state alone does not say where the agent was."""
        if self.recent is not None:
            raise ValueError("encode_state has no history for the recent-cells plane: a "
                             "planner's simulated states do not say where the agent was")
        observation = observe(state, self.agent_id)
        out = self._check(observation, out)
        flat = observation["board"].tobytes()
        where = {}
        for aid in range(self.config.num_agents):
            cell = flat.find(AGENT0 + aid)
            if cell >= 0:
                where[aid] = cell
        agents = state.agents
        return self._planes(observation, out, [a.ammo for a in agents],
                            [a.blast_strength for a in agents], [a.can_kick for a in agents],
                            where)

    def _check(self, observation: dict[str, Any], out: np.ndarray | None) -> np.ndarray:
        board = observation["board"]
        if not isinstance(board, np.ndarray) or board.shape != (self._n, self._n):
            raise ValueError(f"observation board must be a {self._n}x{self._n} array for "
                             f"{self.config.name}, got "
                             f"{getattr(board, 'shape', type(board).__name__)}")
        if board.dtype != np.uint8:
            raise ValueError(f"observation board must be uint8, got {board.dtype}")
        if out is None:
            return np.empty(self._shape, dtype=np.float32)
        if out.shape != self._shape or out.dtype != np.float32:
            raise ValueError(f"out must be float32 {self._shape}, got {out.dtype} {out.shape}")
        return out

    def _planes(self, observation: dict[str, Any], out: np.ndarray, ammo: list[int],
                blast_strength: list[int], can_kick: list[bool],
                where: dict[int, int]) -> np.ndarray:
        """Write every plane; the other agents' abilities and visible cells are given."""
        np.take(_ONE_HOT, observation["board"], axis=1, out=out[0:8])
        out[P_STRENGTH] = observation["bomb_blast_strength"]
        out[P_LIFE] = observation["bomb_life"]
        out[P_DIRECTION] = observation["bomb_moving_direction"]
        out[P_FLAME] = observation["flame_life"]
        out[P_STRENGTH:P_ABILITIES] *= _MAP_SCALE
        # Bomb lives are positive at bombs and 0 elsewhere, so their sign is the bomb plane.
        np.sign(out[P_LIFE], out=out[P_BOMB])
        out[P_AGENTS:P_STRENGTH] = 0.0

        alive = observation["alive"]
        me = self.agent_id
        abilities = [0.0] * (3 * MAX_AGENTS)
        agent_planes = out[P_AGENTS:P_STRENGTH].reshape(MAX_AGENTS, -1)
        for slot, aid in enumerate(self.order):
            if AGENT0 + aid not in alive:
                continue
            if aid == me:
                r, c = observation["position"]
                agent_planes[slot, int(r) * self._n + int(c)] = 1.0
                a, s, k = (observation["ammo"], observation["blast_strength"],
                           observation["can_kick"])
            else:
                cell = where.get(aid)
                if cell is not None:
                    agent_planes[slot, cell] = 1.0
                a, s, k = ammo[aid], blast_strength[aid], can_kick[aid]
            abilities[3 * slot] = a / AMMO_SCALE
            abilities[3 * slot + 1] = s / STRENGTH_SCALE
            abilities[3 * slot + 2] = 1.0 if k else 0.0
        out[P_ABILITIES:NUM_PLANES] = np.array(abilities, dtype=np.float32)[:, None, None]
        return out


def global_planes(state: State) -> np.ndarray:
    """The whole game as 28 planes, for a centralised critic (MAPPO's global state): the
    layout and scaling of the observation planes, but seen by no one: no fog, the agents in
    id order (planes 8-11 and 16-27 by agent id, not self first), and every agent's true
    ammo, blast strength and kick from the state (nothing tracked). Dead agents and the
    slots a 2-agent config does not use are empty, as in the observation planes."""
    n = state.config.board_size
    out = np.zeros((NUM_PLANES, n, n), dtype=np.float32)
    board = np.frombuffer(state.board, dtype=np.uint8)
    out[:P_AGENTS] = _ONE_HOT[:, board].reshape(P_AGENTS, n, n)
    flat = out.reshape(NUM_PLANES, n * n)
    for b in state.bombs:
        flat[P_BOMB, b.position] = 1.0
        flat[P_STRENGTH, b.position] = b.blast_strength / STRENGTH_SCALE
        flat[P_LIFE, b.position] = b.life / LIFE_SCALE
        flat[P_DIRECTION, b.position] = b.moving_direction / DIRECTION_SCALE
    for f in state.flames:  # observed life is life + 1 (3, 2, 1); later flames overwrite
        flat[P_FLAME, f.position] = (f.life + 1) / FLAME_SCALE
    for a in state.agents:
        if not a.alive:
            continue
        flat[P_AGENTS + a.id, a.position] = 1.0
        out[P_ABILITIES + 3 * a.id] = a.ammo / AMMO_SCALE
        out[P_ABILITIES + 3 * a.id + 1] = a.blast_strength / STRENGTH_SCALE
        out[P_ABILITIES + 3 * a.id + 2] = float(a.can_kick)
    return out


__all__ = ["AMMO_SCALE", "DIRECTION_SCALE", "FLAME_SCALE", "FeatureEncoder", "LIFE_SCALE",
           "NUM_PLANES", "P_ABILITIES", "P_RECENT", "RECENT_CELLS", "RecentCells",
           "STRENGTH_SCALE", "agent_order", "global_planes", "plane_count"]
