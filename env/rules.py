"""The transition function: ``step(state, actions) -> (state, rewards, done, info)``.

The phases follow ``docs/rules.md`` ("One step, in order"), in its order and numbering, and
reproduce the reference forward model's conflict resolution exactly (including its quirks).
Each phase is a short function over a `_Scratch` that lives only for one call; the input
`State` is never touched, so a tree search can keep any number of states alive.
"""
from __future__ import annotations

from functools import lru_cache, partial
from typing import NamedTuple, Sequence

from .constants import (AGENT0, BOMB, FLAMES, KICK, EXTRA_BOMB, INCR_RANGE, LAY_BOMB, MAX_AMMO,
                        NEW_BOMB_LIFE, NEW_FLAME_LIFE, PASSAGE, RIGID, WOOD, GameType, Result)
from .state import AgentState, Bomb, Flame, State, owner_ids

_WALLS = (RIGID, WOOD)
# Builds a NamedTuple from an iterable of its fields without the Python-level ``__new__``
# that ``Bomb(...)`` runs (several times cheaper; the step builds a few per call).
_new = tuple.__new__
_new_agent = partial(_new, AgentState)
_new_bomb = partial(_new, Bomb)
# Enum members as plain module constants: ``GameType.FFA`` is a class-attribute lookup.
_FFA, _TEAM, _INCOMPLETE = GameType.FFA, GameType.Team, Result.Incomplete
# Cells a moving or kicked bomb cannot enter: walls and power-ups.
_BOMB_BLOCKERS = frozenset((RIGID, WOOD, EXTRA_BOMB, INCR_RANGE, KICK))


@lru_cache(maxsize=None)
def neighbors(n: int) -> tuple[tuple[int, int, int, int, int], ...]:
    """``neighbors(n)[cell][action]``: the cell one move away (action 0 is the cell itself),
    or -1 off the board. Precomputed so the step never does row/col arithmetic."""
    table = []
    for cell in range(n * n):
        r, c = divmod(cell, n)
        table.append((
            cell,
            cell - n if r > 0 else -1,
            cell + n if r < n - 1 else -1,
            cell - 1 if c > 0 else -1,
            cell + 1 if c < n - 1 else -1,
        ))
    return tuple(table)


@lru_cache(maxsize=None)
def _flame_table(n: int, num_agents: int) -> tuple[tuple[tuple[Flame, ...], ...], ...]:
    """``_flame_table(n, a)[owners][life][cell]``: the one shared ``Flame(cell, life,
    owners)`` for every life a step creates and every owner mask (flames are immutable
    values, so states may share them; building a NamedTuple costs more than three
    lookups)."""
    return tuple(tuple(tuple(_new(Flame, (cell, life, owners)) for cell in range(n * n))
                       for life in range(NEW_FLAME_LIFE + 1))
                 for owners in range(1 << num_agents))


class StepResult(NamedTuple):
    state: State
    rewards: list[int]
    done: bool
    info: dict


def step(state: State, actions: Sequence[int]) -> StepResult:
    """Advance the game by one step under the joint action (one action per agent, dead
    agents' actions ignored). Pure and deterministic: it draws no random numbers."""
    cfg = state.config
    if len(actions) != len(state.agents):
        raise ValueError(f"expected {len(state.agents)} actions, got {len(actions)}")
    n = cfg.board_size
    nb = neighbors(n)
    board = bytearray(state.board)

    table = _flame_table(n, len(state.agents))
    if state.flames:
        flames, items = _age_flames(board, state.flames, state.items, table)
    else:
        flames, items = [], state.items

    # Per-agent mutable fields, indexed by agent id (dead agents keep theirs); one C-level
    # transpose instead of a comprehension per field.
    agents = state.agents
    ids, positions, alive_now, ammo, blast, kick = map(list, zip(*agents))
    alive = [a for a in agents if a.alive]
    acts = []
    for a in alive:
        act = actions[a.id]
        if not 0 <= act <= 5:
            raise ValueError(f"agent {a.id}: action {act!r} is not in 0..5")
        acts.append(int(act))

    bombs = list(map(list, state.bombs))  # [position, life, strength, direction, owner]
    a_cur = [a.position for a in alive]
    a_des = _agent_intents(board, nb, alive, acts, a_cur, bombs, ammo)
    b_cur = [b[0] for b in bombs]
    b_des = _bomb_intents(board, nb, bombs)

    kicked = {}  # bomb index -> index (into `alive`) of the agent that kicked it
    if (a_des != a_cur or b_des != b_cur) and _may_conflict(a_cur, a_des, b_cur, b_des):
        _resolve_moves(board, nb, alive, acts, a_cur, a_des, bombs, b_cur, b_des, kick, kicked)

    for j, b in enumerate(bombs):
        if b_des[j] == b_cur[j] and j not in kicked:
            b[3] = 0  # not moved and not kicked: it stops
        else:
            b[0] = b_des[j]
    for i, a in enumerate(alive):
        dest = a_des[i]
        if dest != a_cur[i]:
            positions[a.id] = dest
            code = board[dest]
            if code == EXTRA_BOMB:
                ammo[a.id] = min(ammo[a.id] + 1, MAX_AMMO)
            elif code == INCR_RANGE:
                blast[a.id] = min(blast[a.id] + 1, cfg.blast_cap)
            elif code == KICK:
                kick[a.id] = True

    flamed: dict[int, int] = {}  # cell -> owner bits of the bombs whose blast covered it
    if bombs:
        bombs, flamed = _tick_and_explode(board, nb, bombs, ammo)
        for b in bombs:
            board[b[0]] = BOMB
        if flamed:
            flames.extend([table[flamed[p]][NEW_FLAME_LIFE][p] for p in sorted(flamed)])
    for f in flames:
        board[f.position] = FLAMES

    deaths, burned_by = {}, {}
    for a in alive:
        p = positions[a.id]
        if board[p] == FLAMES:
            alive_now[a.id] = False
            # Two attributions (docs/rules.md, "Deaths"): "deaths", whose blasts covered the
            # cell this step (empty when it walked into or stayed in older flames), and
            # "burned_by", the owners of every flame on its cell, old or new. The victim's
            # own id in the first is a suicide by blast; in the second, by the paper's
            # definition (a death caused by a bomb it placed earlier).
            deaths[a.id] = owner_ids(flamed.get(p, 0))
            mask = 0
            for f in flames:
                if f.position == p:
                    mask |= f.owners
            burned_by[a.id] = owner_ids(mask)
        else:
            board[p] = AGENT0 + a.id

    new_agents = tuple(map(_new_agent, zip(ids, positions, alive_now, ammo, blast, kick)))
    new_state = State(cfg, state.step_count + 1, bytes(board), new_agents,
                      tuple(map(_new_bomb, bombs)), tuple(flames), items)
    done, rewards, info = outcome(new_state)
    if deaths:
        info["deaths"] = deaths
        info["burned_by"] = burned_by
    return _new(StepResult, (new_state, rewards, done, info))


# --- 1. flames age ---------------------------------------------------------------------


def _age_flames(board: bytearray, flames_in: tuple[Flame, ...],
                items: tuple[tuple[int, int], ...],
                table: tuple[tuple[Flame, ...], ...]) -> tuple[list[Flame], tuple]:
    """A flame with life 0 is removed and its cell becomes the item hidden there, if any,
    else Passage; every other flame loses one life and is drawn again. Flames of different
    ages on one item cell lose the item (the first death reveals it, the survivor paints it
    over, and its own death finds no item)."""
    # Shared flames for the lives a step creates; whatever else a hand-made state holds
    # (other lives, negative cells or masks) is built afresh, so the result is the same.
    flames = [table[f.owners][f.life - 1][f.position]
              if 0 < f.life <= NEW_FLAME_LIFE and f.position >= 0 and 0 <= f.owners < len(table)
              else _new(Flame, (f.position, f.life - 1, f.owners)) for f in flames_in if f.life]
    if len(flames) != len(flames_in):
        # A burst of dying flames mostly lands on plain cells: look items up only there.
        item_cells = {cell for cell, _ in items}
        for f in flames_in:
            if f.life:
                continue
            code = PASSAGE
            if f.position in item_cells:
                for k, (cell, item) in enumerate(items):
                    if cell == f.position:
                        code = item
                        items = items[:k] + items[k + 1:]
                        break
            board[f.position] = code
    for f in flames:
        board[f.position] = FLAMES
    return flames, items


# --- 2. agent intents, 3. bomb intents --------------------------------------------------


def _agent_intents(board, nb, alive, acts, a_cur, bombs, ammo) -> list[int]:
    """Each living agent, in id order, leaves Passage behind; Bomb lays a bomb (life 10,
    ticked to 9 this step) when it has ammo and none lies on its cell; a move is wanted when
    the target is on the board and not a wall. Agents, bombs, flames and power-ups are all
    allowed targets at this stage."""
    a_des = list(a_cur)
    for i, a in enumerate(alive):
        pos = a.position
        board[pos] = PASSAGE
        act = acts[i]
        if act == LAY_BOMB:
            if ammo[a.id] > 0 and all(b[0] != pos for b in bombs):
                ammo[a.id] -= 1
                bombs.append([pos, NEW_BOMB_LIFE, a.blast_strength, 0, a.id])
        elif act:
            target = nb[pos][act]
            if target >= 0 and board[target] not in _WALLS:
                a_des[i] = target
    return a_des


def _bomb_intents(board, nb, bombs) -> list[int]:
    """Each bomb, in list order, leaves Passage behind; a moving bomb wants the next cell
    along its direction if that is on the board and neither a wall nor a power-up (flames do
    not stop it)."""
    b_des = []
    for b in bombs:
        pos = b[0]
        board[pos] = PASSAGE
        if b[3]:
            target = nb[pos][b[3]]
            if target >= 0 and board[target] not in _BOMB_BLOCKERS:
                pos = target
        b_des.append(pos)
    return b_des


# --- 4.-7. conflicts: swaps, same-target collisions, kicks, late conflicts ---------------


def _may_conflict(a_cur, a_des, b_cur, b_des) -> bool:
    """False when no phase of `_resolve_moves` could change anything: no bomb moves and
    the movers' targets are distinct cells that hold no agent and no bomb (so there is no
    swap, no shared target, and no kick or late conflict). Most steps end here."""
    if b_des != b_cur:
        return True
    occupied = set(a_cur)
    occupied.update(b_cur)
    for i, d in enumerate(a_des):
        if d != a_cur[i]:
            if d in occupied:
                return True
            occupied.add(d)
    return False


def _resolve_moves(board, nb, alive, acts, a_cur, a_des, bombs, b_cur, b_des, kick,
                   kicked) -> None:
    """Edits ``a_des``/``b_des`` in place until every conflict is resolved; records
    successful kicks in ``kicked`` and sets a kicked bomb's direction."""
    num_a, num_b = len(alive), len(bombs)

    # 4. Swaps. A crossing is keyed by the border between two cells. Two agents crossing it
    # both stay; two bombs both stay; an agent and a bomb: only the bomb stays.
    crossings: dict[tuple[int, int], tuple[int, bool]] = {}
    for i in range(num_a):
        if a_des[i] != a_cur[i]:
            border = (min(a_cur[i], a_des[i]), max(a_cur[i], a_des[i]))
            other = crossings.get(border)
            if other is not None:
                a_des[i] = a_cur[i]
                a_des[other[0]] = a_cur[other[0]]
            else:
                crossings[border] = (i, True)
    for j in range(num_b):
        if b_des[j] != b_cur[j]:
            border = (min(b_cur[j], b_des[j]), max(b_cur[j], b_des[j]))
            other = crossings.get(border)
            if other is not None:
                b_des[j] = b_cur[j]
                if not other[1]:
                    b_des[other[0]] = b_cur[other[0]]
            else:
                crossings[border] = (j, False)

    # 5. Same-target collisions, until nothing changes: a mover stays when more than one
    # agent or more than one bomb wants its target; staying adds to the occupancy of the cell
    # it stays on (and nothing is subtracted where it no longer goes), so this can cascade.
    a_occ: dict[int, int] = {}
    b_occ: dict[int, int] = {}
    for p in a_des:
        a_occ[p] = a_occ.get(p, 0) + 1
    for p in b_des:
        b_occ[p] = b_occ.get(p, 0) + 1
    change = True
    while change:
        change = False
        for i in range(num_a):
            d, c = a_des[i], a_cur[i]
            if d != c and (a_occ.get(d, 0) > 1 or b_occ.get(d, 0) > 1):
                a_des[i] = c
                a_occ[c] = a_occ.get(c, 0) + 1
                change = True
        for j in range(num_b):
            d, c = b_des[j], b_cur[j]
            if d != c and (b_occ.get(d, 0) > 1 or a_occ.get(d, 0) > 1):
                b_des[j] = c
                b_occ[c] = b_occ.get(c, 0) + 1
                change = True
    if not num_b:
        return

    # 6. Kicks: for each bomb whose wanted cell is also an agent's wanted cell.
    kicker_of: dict[int, int] = {}  # agent index -> bomb index
    late_bombs: list[tuple[int, int]] = []
    late_agents: list[tuple[int, int]] = []
    for j in range(num_b):
        d = b_des[j]
        if not a_occ.get(d, 0):
            continue
        i = next((i for i in range(num_a) if a_des[i] == d), None)
        if i is None:
            continue
        if d == a_cur[i]:
            # The agent did not move: a bomb that moved in goes back (and will stop).
            if d != b_cur[j]:
                late_bombs.append((j, b_cur[j]))
            continue
        if not kick[alive[i].id]:
            late_bombs.append((j, b_cur[j]))
            late_agents.append((i, a_cur[i]))
            continue
        direction = acts[i]
        target = nb[d][direction]
        if (target >= 0 and not a_occ.get(target, 0) and not b_occ.get(target, 0)
                and board[target] not in _BOMB_BLOCKERS):
            # The kicker takes the bomb's cell, so that cell no longer counts a bomb.
            b_occ[d] = 0
            late_bombs.append((j, target))
            kicked[j] = i
            kicker_of[i] = j
            bombs[j][3] = direction
        else:
            late_bombs.append((j, b_cur[j]))
            late_agents.append((i, a_cur[i]))
    for j, p in late_bombs:
        b_des[j] = p
        b_occ[p] = b_occ.get(p, 0) + 1
    for i, p in late_agents:
        a_des[i] = p
        a_occ[p] = a_occ.get(p, 0) + 1

    # 7. Late conflicts: an agent and a bomb may share a cell only if neither moved. A mover
    # that loses goes back; undoing a kick sends the kicker (or the bomb) back too.
    change = bool(late_bombs or late_agents)
    while change:
        change = False
        for i in range(num_a):
            d, c = a_des[i], a_cur[i]
            if d != c and (a_occ.get(d, 0) > 1 or b_occ.get(d, 0) != 0):
                j = kicker_of.pop(i, None)
                if j is not None:
                    b_des[j] = b_cur[j]
                    b_occ[b_cur[j]] = b_occ.get(b_cur[j], 0) + 1
                    del kicked[j]
                a_des[i] = c
                a_occ[c] = a_occ.get(c, 0) + 1
                change = True
        for j in range(num_b):
            d, c = b_des[j], b_cur[j]
            if d == c and j not in kicked:
                continue
            if b_occ.get(d, 0) > 1 or a_occ.get(d, 0) != 0:
                b_des[j] = c
                b_occ[c] = b_occ.get(c, 0) + 1
                i = kicked.pop(j, None)
                if i is not None:
                    a_des[i] = a_cur[i]
                    a_occ[a_cur[i]] = a_occ.get(a_cur[i], 0) + 1
                    del kicker_of[i]
                change = True


# --- 9.-10. bomb timers and chain explosions --------------------------------------------


def _tick_and_explode(board, nb, bombs, ammo) -> tuple[list[list[int]], dict[int, int]]:
    """Every bomb loses a life and explodes at 0, or at once when it now lies on flames.
    An explosion returns one ammo to its owner (dead or alive, at most 10) and flames its own
    cell plus up to strength-1 cells each way; a ray stops at the edge, before rigid, and
    after the first wood; it passes power-ups, agents, bombs and flames. Bombs on flamed
    cells explode in the next round of the same step. Rays read the board as it was before
    this step's explosions, so wood flamed by one bomb still stops the next bomb's ray.
    Returns the remaining bombs and the flamed cells, each with the owner bits of the bombs
    whose blast covered it."""
    exploding = False
    for b in bombs:
        b[1] -= 1
        if b[1] == 0:
            exploding = True
        elif board[b[0]] == FLAMES:
            b[1] = 0
            exploding = True
    flamed: dict[int, int] = {}
    while exploding:
        exploding = False
        remaining = []
        for b in bombs:
            if b[1] != 0:
                remaining.append(b)
                continue
            ammo[b[4]] = min(ammo[b[4]] + 1, MAX_AMMO)
            origin = b[0]
            cells = {origin}
            reach = b[2] - 1
            for direction in (1, 2, 3, 4):
                cell = origin
                for _ in range(reach):
                    cell = nb[cell][direction]
                    if cell < 0:
                        break
                    code = board[cell]
                    if code == RIGID:
                        break
                    cells.add(cell)
                    if code == WOOD:
                        break
            bit = 1 << b[4]
            for cell in cells:
                flamed[cell] = flamed.get(cell, 0) | bit
        bombs = remaining
        for b in bombs:
            if b[0] in flamed:
                b[1] = 0
                exploding = True
    return bombs, flamed


# --- after the step: done, rewards, info -------------------------------------------------


def outcome(state: State, training_agent: int | None = None) -> tuple[bool, list[int], dict]:
    """``(done, rewards, info)`` for a state just produced by a step (its step count already
    advanced). Rules as the reference's v0 env (FFA, OneVsOne, Team)."""
    cfg = state.config
    agents = state.agents
    alive_ids = [a.id for a in agents if a.alive]
    over_time = state.step_count >= cfg.max_steps
    if cfg.game_type == _TEAM:
        teams = cfg.teams
        done = over_time or len(alive_ids) <= 1 or any(alive_ids == list(t) for t in teams)
        winner = next((t for t in teams if alive_ids and set(alive_ids) <= set(t)), None)
        if winner is not None:
            rewards = [1 if a.id in winner else -1 for a in agents]
        elif over_time or not alive_ids:
            rewards = [-1] * len(agents)
        else:
            rewards = [0] * len(agents)
        if not done:
            info = {"result": Result.Incomplete}
        elif rewards == [-1] * len(agents):
            info = {"result": Result.Tie}
        else:
            info = {"result": Result.Win, "winners": [i for i, r in enumerate(rewards) if r == 1]}
        return done, rewards, info

    if len(alive_ids) > 1 and not over_time and (
            training_agent is None or training_agent in alive_ids):
        # The usual case first: the game goes on.
        if cfg.game_type == _FFA:
            return False, [0 if a.alive else -1 for a in agents], {"result": _INCOMPLETE}
        return False, [0] * len(agents), {"result": _INCOMPLETE}
    done = over_time or len(alive_ids) <= 1 or (
        training_agent is not None and training_agent not in alive_ids)
    if len(alive_ids) == 1:
        rewards = [1 if a.alive else -1 for a in agents]
    elif over_time:
        rewards = [-1] * len(agents)
    elif cfg.game_type == GameType.FFA:
        rewards = [0 if a.alive else -1 for a in agents]
    else:
        rewards = [0] * len(agents)
    if not done:
        info = {"result": Result.Incomplete}
    elif len(alive_ids) != 1:
        info = {"result": Result.Tie}
    else:
        info = {"result": Result.Win, "winners": alive_ids}
    return done, rewards, info
