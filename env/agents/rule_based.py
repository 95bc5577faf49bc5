"""The rule-based opponent (the spec's "The rule-based opponent"; the reference's SimpleAgent
in spirit, written independently).

Every decision runs two searches over the observed board, both on bitboards (a set of cells is
one Python int, bit ``r*n+c``), which keeps a decision well under a millisecond:

* a **breadth-first search** to depth 10 from the agent's cell (rigid, wood, flames, fog,
  bombs and other agents block; the agent's own cell may hold its bomb), giving the distance
  to enemies, power-ups and wood and the first moves that lead there;
* a **time-aware escape check**: the known bombs are played forward (life, chain explosions,
  wood burnt by earlier blasts, kicked bombs along their path) into a mask of the cells that
  are ablaze at each future step, and a forward pass over ``(cell, time)`` tells, for each
  first action, whether some sequence of moves outlives every blast and how soon it reaches a
  cell that stays safe. This is stricter than the reference's "a free cell off the bomb's
  row and column", which is why this agent dies less often.

Priorities, as the spec lists them: (1) escape when a blast will reach its cell (with
wariness N, first by a way no enemy could cut off within N moves); (2) bomb an adjacent
enemy if an escape exists afterwards; (3) move towards an enemy within 3 steps; (4) towards
a power-up within 2; (5) bomb adjacent wood if it can escape; (6) towards wood within 2
(with a bomb in hand); (7) a random safe move that avoids its last 6 cells. Only moves that
keep an escape are taken, and the errands (3), (4), (6) only onto cells no blast will reach.
``docs/agents.md`` has the figures.
"""
from __future__ import annotations

from collections import deque
from functools import lru_cache
from typing import Any, NamedTuple, Sequence

from ..constants import (AGENT0, AGENT_DUMMY, BOMB, DOWN, FLAMES, FOG, LAY_BOMB, LEFT,
                         NEW_BOMB_LIFE, POWERUPS, RIGHT, RIGID, RULE_ENEMY_RANGE,
                         RULE_FLAME_STEPS, RULE_HORIZON, RULE_POWERUP_RANGE,
                         RULE_RECENT_LENGTH, RULE_SEARCH_DEPTH, RULE_WARINESS, RULE_WOOD_RANGE,
                         SPLITMIX_GAMMA, SPLITMIX_MIX1, SPLITMIX_MIX2, STOP, UP, WOOD)
from .base import Agent

MOVES = (STOP, UP, DOWN, LEFT, RIGHT)
# The parameters live in `env.constants` (the compiled twin reads the same ones).
SEARCH_DEPTH = RULE_SEARCH_DEPTH
ENEMY_RANGE = RULE_ENEMY_RANGE
POWERUP_RANGE = RULE_POWERUP_RANGE
WOOD_RANGE = RULE_WOOD_RANGE
RECENT_LENGTH = RULE_RECENT_LENGTH
WARINESS = RULE_WARINESS
# A new bomb explodes 10 steps after the step that laid it; its flames last 3 steps more.
HORIZON = RULE_HORIZON
FLAME_STEPS = RULE_FLAME_STEPS


class Masks(NamedTuple):
    """Bitboard helpers for an n x n board."""

    n: int
    full: int
    not_col0: int
    not_last_col: int


@lru_cache(maxsize=None)
def masks(n: int) -> Masks:
    full = (1 << (n * n)) - 1
    col0 = sum(1 << (r * n) for r in range(n))
    last = sum(1 << (r * n + n - 1) for r in range(n))
    return Masks(n, full, full & ~col0, full & ~last)


def expand(s: int, m: Masks) -> int:
    """``s`` plus every cell one move away from it."""
    n = m.n
    return (s | (s >> n) | ((s << n) & m.full) | ((s << 1) & m.not_col0)
            | ((s >> 1) & m.not_last_col))


def shift(s: int, action: int, m: Masks) -> int:
    """The cells one ``action`` away from the cells of ``s``."""
    if action == UP:
        return s >> m.n
    if action == DOWN:
        return (s << m.n) & m.full
    if action == LEFT:
        return (s >> 1) & m.not_last_col
    if action == RIGHT:
        return (s << 1) & m.not_col0
    return s


def bits(s: int):
    """The cell indices set in ``s``."""
    while s:
        low = s & -s
        yield low.bit_length() - 1
        s ^= low


class BombView(NamedTuple):
    cell: int
    life: int
    """Steps until it explodes on its own (1..10)."""
    strength: int
    direction: int
    """0 or the action (1..4) it slides along."""


class View(NamedTuple):
    """What the agent reads from one observation, as bitboards."""

    m: Masks
    pos: int
    rigid: int
    wood: int
    blocked: int
    """Cells it cannot enter now (walls, fog, bombs, flames, other agents)."""
    enemies: int
    powerups: int
    bombs: tuple[BombView, ...]
    flames: tuple[tuple[int, int], ...]
    """(cell, steps it still burns)."""
    ammo: int
    strength: int


@lru_cache(maxsize=None)
def _table(codes: frozenset[int]) -> bytes:
    """A ``bytes.translate`` table sending ``codes`` to ``"1"`` and every other code to
    ``"0"``: translating the board and reading it as a binary number gives a bitboard."""
    return bytes(0x31 if code in codes else 0x30 for code in range(256))


def _bitboard(board: bytes, codes: frozenset[int]) -> int:
    # Bit i is cell i, so the row-major string is read back to front.
    return int(board.translate(_table(codes))[::-1], 2)


_RIGID = frozenset((RIGID,))
_WOOD = frozenset((WOOD,))
_POWERUPS = frozenset(POWERUPS)
# Fog is unknown ground: never entered. Agents (self excluded below) block as in the reference.
_BLOCKING = frozenset((RIGID, WOOD, BOMB, FLAMES, FOG, AGENT0, AGENT0 + 1, AGENT0 + 2,
                       AGENT0 + 3))


def read_observation(obs: dict[str, Any]) -> View:
    """Bitboards and bomb/flame lists from a reference-style observation dict."""
    board_arr = obs["board"]
    n = board_arr.shape[0]
    board = board_arr.tobytes()
    r, c = obs["position"]
    pos = int(r) * n + int(c)
    enemy_codes = frozenset(int(e) for e in obs["enemies"]) - {AGENT_DUMMY}
    rigid = _bitboard(board, _RIGID)
    wood = _bitboard(board, _WOOD)
    powerups = _bitboard(board, _POWERUPS)
    walls_etc = _bitboard(board, _BLOCKING)
    enemies = _bitboard(board, enemy_codes) & ~(1 << pos) if enemy_codes else 0
    life = obs["bomb_life"].ravel()
    strength = obs["bomb_blast_strength"].ravel()
    direction = obs["bomb_moving_direction"].ravel()
    bombs = []
    for cell in strength.nonzero()[0].tolist():
        bombs.append(BombView(cell, int(life[cell]), int(strength[cell]), int(direction[cell])))
        walls_etc |= 1 << cell
    flame_life = obs["flame_life"].ravel()
    # The observation shows flame life + 1: a cell showing f burns during the next f-1 steps.
    flames = tuple((cell, int(flame_life[cell]) - 1) for cell in flame_life.nonzero()[0].tolist())
    return View(masks(n), pos, rigid, wood, walls_etc & ~(1 << pos), enemies, powerups,
                tuple(bombs), flames, int(obs["ammo"]), int(obs["blast_strength"]))


def _slide_path(v: View, b: BombView) -> list[int]:
    """Cells a sliding bomb occupies at steps 0..life, if nothing but walls, power-ups, other
    bombs and the board edge stops it (an agent may stop it sooner, on one of these cells)."""
    path = [b.cell]
    cell = b.cell
    stoppers = v.rigid | v.wood | v.powerups | sum(1 << o.cell for o in v.bombs if o is not b)
    for _ in range(b.life):
        if b.direction:
            nxt = shift(1 << cell, b.direction, v.m)
            if nxt and not nxt & stoppers:
                cell = nxt.bit_length() - 1
        path.append(cell)
    return path


def _blast(v: View, cell: int, strength: int, burnt: int) -> tuple[int, int]:
    """``(cells, wood hit)`` of an explosion at ``cell``: rays stop before rigid walls and on
    wood, except wood already burnt (``burnt``), which the fire passes."""
    m = v.m
    cells = 1 << cell
    hit = 0
    solid_wood = v.wood & ~burnt
    for action in (UP, DOWN, LEFT, RIGHT):
        cur = 1 << cell
        for _ in range(strength - 1):
            cur = shift(cur, action, m)
            if not cur or cur & v.rigid:
                break
            cells |= cur
            if cur & solid_wood:
                hit |= cur
                break
    return cells, hit


class Danger(NamedTuple):
    """The known future: ``fire[t]`` cells ablaze after step t, ``opened[t]`` blocked cells
    (bombs, flames) that can be entered from step t on, and ``calm[t]`` cells that never burn
    from step t on (up to ``horizon``, the last step anything known burns, plus one)."""

    fire: list[int]
    opened: list[int]
    calm: list[int]
    horizon: int


def danger(v: View, extra: BombView | None = None) -> Danger:
    """Play the known bombs (and ``extra``, a bomb about to be laid) forward: each explodes
    at the first step its life runs out or another blast reaches it."""
    bombs = list(v.bombs) + ([extra] if extra else [])
    paths = [_slide_path(v, b) if b.direction else None for b in bombs]
    when = [b.life for b in bombs]
    done = [False] * len(bombs)
    fire = [0] * (HORIZON + 1)
    opened = [0] * (HORIZON + 1)
    for cell, steps in v.flames:
        for t in range(1, min(steps, HORIZON) + 1):
            fire[t] |= 1 << cell
        # The step after its last one the flame is gone and the cell can be entered.
        opened[min(steps + 1, HORIZON)] |= 1 << cell
    for j, path in enumerate(paths):
        # A bomb that slides onto a burning cell goes off in that step.
        if path is not None:
            when[j] = next((t for t in range(1, when[j]) if fire[t] >> path[t] & 1), when[j])
    burnt = 0
    last = max((s for _, s in v.flames), default=0)
    while not all(done):
        i = min((j for j in range(len(bombs)) if not done[j]), key=lambda j: when[j])
        t = when[i]
        # Bombs going off in the same step share the wood they see (the board updates after).
        group = [j for j in range(len(bombs)) if not done[j] and when[j] == t]
        new_burnt = 0
        k = 0
        while k < len(group):
            j = group[k]
            k += 1
            done[j] = True
            b = bombs[j]
            cells = 0
            if paths[j] is None:
                cells, hit = _blast(v, b.cell, b.strength, burnt)
                occupied = 1 << b.cell
            else:
                # Unknown where an agent stops it: every cell of its path may be the centre.
                hit = occupied = 0
                for cell in paths[j][:t + 1]:
                    c, h = _blast(v, cell, b.strength, burnt)
                    cells |= c
                    hit |= h
                    occupied |= 1 << cell
            new_burnt |= hit
            for t2 in range(t, min(t + FLAME_STEPS, HORIZON + 1)):
                fire[t2] |= cells
            if t + FLAME_STEPS <= HORIZON:
                opened[t + FLAME_STEPS] |= occupied
            last = max(last, t + FLAME_STEPS - 1)
            for o in range(len(bombs)):
                if done[o] or o in group:
                    continue
                at = bombs[o].cell if paths[o] is None else paths[o][min(t, len(paths[o]) - 1)]
                if cells >> at & 1:
                    when[o] = t
                    group.append(o)
        burnt |= new_burnt
    horizon = min(max(last + 1, 1), HORIZON)
    full = v.m.full
    calm = [0] * (horizon + 2)
    calm[horizon + 1] = full
    for t in range(horizon, -1, -1):
        calm[t] = calm[t + 1] & ~fire[t]
    return Danger(fire, opened, calm, horizon)


class Outlook(NamedTuple):
    """Where a first action leads: whether some continuation outlives every known blast,
    the first step at which it can stand on a cell that never burns again, and the last
    step it can reach alive (which matters only when nothing survives)."""

    survives: bool
    calm_at: int
    lasts: int


def outlook(v: View, d: Danger, first: int, stay_only: bool = False,
            on_bomb: bool = False, contested: Sequence[int] | None = None) -> Outlook | None:
    """Forward pass over (cell, step) after taking ``first``; None if the move is not
    possible (blocked). ``on_bomb``: the agent's cell holds a bomb, so once left it is
    closed (the agent may stay on it). ``stay_only`` is for laying a bomb (it stays)."""
    m = v.m
    pos_bit = 1 << v.pos
    free = m.full & ~v.blocked
    if on_bomb:
        free &= ~pos_bit
    # Flames that die out at the start of step 1 no longer block the first move.
    free |= d.opened[1]
    if stay_only or first == STOP:
        reach = pos_bit
    else:
        reach = shift(pos_bit, first, m) & free
        if not reach:
            return None
    fire = d.fire
    calm = d.calm
    for t in range(1, d.horizon + 1):
        free |= d.opened[t]
        if t > 1:
            reach = (expand(reach, m) & free) | (reach & pos_bit)
        reach &= ~fire[t]
        if contested is not None:
            reach &= ~contested[min(t, len(contested) - 1)]
        if not reach:
            return Outlook(False, -1, t - 1)
        if reach & calm[t]:
            # A cell that never burns again: staying there outlives everything known.
            return Outlook(True, t, d.horizon)
    # Nothing known burns after the horizon, so a cell still reached then is safe for good.
    return Outlook(True, d.horizon, d.horizon)


_CALM = Outlook(True, 1, 1)


def enemy_reach(v: View, steps: int) -> list[int]:
    """``reach[k]``: cells some enemy could stand on (or block with a bomb) after k moves,
    for k = 0..steps; the agent's own cell is never counted."""
    m = v.m
    free = m.full & ~v.blocked & ~(1 << v.pos)
    reach = [v.enemies]
    for _ in range(steps):
        reach.append((expand(reach[-1], m) & free) | v.enemies)
    return reach


class Targets(NamedTuple):
    """Breadth-first layers: ``dist[d]`` is the set of cells at distance d."""

    m: Masks
    pos: int
    dist: list[int]


def search(v: View, depth: int = SEARCH_DEPTH) -> Targets:
    """Breadth-first layers from the agent's cell over the cells it can enter."""
    m = v.m
    free = m.full & ~v.blocked
    seen = frontier = 1 << v.pos
    dist = [seen]
    for _ in range(depth):
        frontier = expand(frontier, m) & free & ~seen
        if not frontier:
            break
        seen |= frontier
        dist.append(frontier)
    return Targets(m, v.pos, dist)


def first_moves_to(t: Targets, goal: int, within: int) -> tuple[int, list[int]]:
    """``(distance, first actions)`` towards the nearest cells of ``goal`` within ``within``
    steps: distance -1 when there is none, 0 when the agent stands on one."""
    for d, layer in enumerate(t.dist[:within + 1]):
        found = layer & goal
        if found:
            break
    else:
        return -1, []
    # Walk the layers back towards the agent: the cells of layer 1 on a shortest path.
    for k in range(d - 1, 0, -1):
        found = expand(found, t.m) & t.dist[k]
    pos_bit = 1 << t.pos
    return d, [a for a in MOVES[1:] if d and shift(pos_bit, a, t.m) & found]


class SplitMix64:
    """The agent's random stream: SplitMix64 (Steele, Lea and Flood's generator), a few
    integer operations that numba compiles to the same 64-bit arithmetic, so that this agent
    and its compiled twin (`env.compiled.rule_based`) draw the very same numbers."""

    __slots__ = ("state",)
    _MASK = (1 << 64) - 1

    def __init__(self, state: int) -> None:
        self.state = state & self._MASK

    def draw(self) -> int:
        self.state = (self.state + SPLITMIX_GAMMA) & self._MASK
        z = self.state
        z = ((z ^ (z >> 30)) * SPLITMIX_MIX1) & self._MASK
        z = ((z ^ (z >> 27)) * SPLITMIX_MIX2) & self._MASK
        return z ^ (z >> 31)


def stream_seed(rng) -> int:
    """The first state of an agent's `SplitMix64`, drawn once from its seeded generator."""
    return int(rng.integers(0, 2**63))


class RuleBasedAgent(Agent):
    """The spec's rule-based opponent; deterministic for a seed. This is the readable
    reference (``rule-based-py``); ``rule-based`` is its compiled twin
    (`env.agents.compiled_rule_based`, on `env.compiled.rule_based`), which chooses the
    same actions from the same seed."""

    name = "rule-based-py"

    def __init__(self, seed: int | None = None, wariness: int = WARINESS) -> None:
        super().__init__(seed)
        if wariness < 0:
            raise ValueError(f"wariness must be >= 0, got {wariness}")
        # When fleeing, first look for an escape no enemy could cut off within this many
        # moves (0: plan around the known bombs only, as the reference does).
        self.wariness = wariness
        self._recent: deque[int] = deque(maxlen=RECENT_LENGTH)
        self._stream = SplitMix64(stream_seed(self.rng))

    def reset(self) -> None:
        self._recent.clear()

    def _pick(self, options: Sequence[int]) -> int:
        # One draw per choice among several; ``options`` are always in ascending action
        # order, which the compiled twin's bit sets keep too.
        return options[self._stream.draw() % len(options)] if len(options) > 1 else options[0]

    def act(self, observation: dict[str, Any], state=None) -> int:
        v = read_observation(observation)
        action = self.decide(v)
        self._recent.append(v.pos)
        return action

    def decide(self, v: View) -> int:
        """The action for a parsed observation (rules 1 to 7)."""
        on_bomb = any(b.cell == v.pos for b in v.bombs)
        if v.bombs or v.flames:
            d = danger(v)
            looks = {a: outlook(v, d, a, on_bomb=on_bomb) for a in MOVES}
        else:  # nothing burns or will burn: every possible move is safe for good
            free = v.m.full & ~v.blocked
            looks = {a: _CALM if a == STOP or shift(1 << v.pos, a, v.m) & free else None
                     for a in MOVES}
        safe = [a for a in MOVES if looks[a] is not None and looks[a].survives]
        stay = looks[STOP]

        # (1) A blast will reach this cell: head for the soonest lasting shelter.
        if not (stay.survives and stay.calm_at <= 1):
            if safe and self.wariness and v.enemies:
                # An enemy can step into the way (both then stay put) or lay a bomb across
                # it: an escape through cells it cannot reach first is worth more.
                cut = enemy_reach(v, self.wariness)
                wary = {a: outlook(v, d, a, on_bomb=on_bomb, contested=cut) for a in safe}
                sure = [a for a in safe if wary[a].survives]
                if sure:
                    best = min(wary[a].calm_at for a in sure)
                    return self._pick([a for a in sure if wary[a].calm_at == best])
            if safe:
                best = min(looks[a].calm_at for a in safe)
                return self._pick([a for a in safe if looks[a].calm_at == best])
            possible = [a for a in MOVES if looks[a] is not None]
            longest = max(looks[a].lasts for a in possible)
            return self._pick([a for a in possible if looks[a].lasts == longest])

        # Errands (chasing, collecting, wood) only step onto cells no known blast will reach:
        # a detour through a blast line "with an escape" is how the reference gets caught.
        steady = [a for a in safe if looks[a].calm_at <= 1]
        t = search(v)
        can_bomb = v.ammo > 0 and not on_bomb
        # (2) An enemy is adjacent: bomb it if an escape remains afterwards.
        enemy_d, enemy_moves = first_moves_to(t, expand(v.enemies, v.m) & ~v.enemies,
                                              ENEMY_RANGE - 1)
        if enemy_d == 0 and can_bomb and self._bomb_is_safe(v):
            return LAY_BOMB
        # (3) An enemy within 3 steps: go next to it.
        moves = [a for a in enemy_moves if a in steady]
        if moves:
            return self._pick(moves)
        # (4) A power-up within 2 steps.
        _, moves = first_moves_to(t, v.powerups, POWERUP_RANGE)
        moves = [a for a in moves if a in steady]
        if moves:
            return self._pick(moves)
        # (5) Next to wood: bomb it if it can escape.
        beside_wood = expand(v.wood, v.m) & ~v.wood
        wood_d, wood_moves = first_moves_to(t, beside_wood, WOOD_RANGE - 1)
        if wood_d == 0 and can_bomb and self._bomb_is_safe(v):
            return LAY_BOMB
        # (6) Wood within 2 steps, with a bomb in hand.
        if v.ammo > 0:
            moves = [a for a in wood_moves if a in steady]
            if moves:
                return self._pick(moves)
        # (7) Wander: safe moves (cells off every blast first), not back to recent cells.
        calm = [a for a in safe if looks[a].calm_at <= 1] or safe
        walks = [a for a in calm if a != STOP]
        if not walks:
            return STOP
        fresh = [a for a in walks if self._dest(v, a) not in self._recent]
        if fresh:
            return self._pick(fresh)
        # All recently seen (a dead end): back out by the cell seen longest ago, rather than
        # wait there as the reference does.
        recent = list(self._recent)
        age = {a: recent[::-1].index(self._dest(v, a)) for a in walks}
        oldest = max(age.values())
        return self._pick([a for a in walks if age[a] == oldest])

    @staticmethod
    def _bomb_is_safe(v: View) -> bool:
        """Whether, after laying a bomb here now, some escape outlives every blast."""
        d = danger(v, BombView(v.pos, NEW_BOMB_LIFE, v.strength, 0))
        look = outlook(v, d, STOP, stay_only=True, on_bomb=True)
        return look is not None and look.survives

    @staticmethod
    def _dest(v: View, action: int) -> int:
        return shift(1 << v.pos, action, v.m).bit_length() - 1


def parse_wariness(argument: str | None, name: str = "rule-based") -> int:
    """The wariness of a ``name[:N]`` agent spec's argument (`WARINESS` when absent)."""
    if argument is None:
        return WARINESS
    try:
        wariness = int(argument)
    except ValueError:
        raise ValueError(f"{name} takes a wariness (an integer >= 0), got {argument!r}") \
            from None
    if wariness < 0:
        raise ValueError(f"wariness must be >= 0, got {wariness}")
    return wariness


def rule_based_factory(argument: str | None, seed: int | None) -> RuleBasedAgent:
    """``make_agent`` factory: ``"rule-based-py"`` or ``"rule-based-py:N"`` with wariness
    N."""
    return RuleBasedAgent(seed, wariness=parse_wariness(argument, "rule-based-py"))
