"""The game state: a small immutable value, its JSON form, and the reference's saved-state form.

Positions are flat cell indices ``row * board_size + col`` inside the simulator (cheap to
compare, hash and use as board offsets); the JSON forms use ``[row, col]`` as the spec does.
"""
from __future__ import annotations

import dataclasses
import json
import numbers
from typing import Any, NamedTuple

import numpy as np

from .config import GameConfig, get_config, CONFIGS
from .constants import AGENT0, AGENT_DUMMY, BOMB, DEFAULT_BOMB_LIFE, FLAMES, FOG, MAX_AMMO, \
    NEW_FLAME_LIFE, POWERUPS, WOOD, GameType


class AgentState(NamedTuple):
    id: int
    position: int
    """Flat cell index."""
    alive: bool
    ammo: int
    blast_strength: int
    can_kick: bool


class Bomb(NamedTuple):
    position: int
    life: int
    """Internal life: 9 right after the step that laid it; explodes when it reaches 0."""
    blast_strength: int
    moving_direction: int
    """0 when still, else the action (1..4) it moves along."""
    owner: int


class Flame(NamedTuple):
    position: int
    life: int
    """Internal life: 2 when new; the observation shows life + 1."""
    owners: int = 0
    """Bit mask of the agents whose bombs made this flame (bit i: agent i), kept as it ages;
    0 when unknown (a state written without owners). It decides nothing in the game, only
    whom a death in these flames is blamed on (a suicide when the victim's own bit is set)."""


def owner_ids(mask: int) -> list[int]:
    """The agent ids in an owner bit mask, ascending."""
    return [i for i in range(int(mask).bit_length()) if mask >> i & 1]


class State:
    """One game position. Treat it as a value: `step` builds a new one and never edits this.

    ``board`` is ``bytes`` of length n*n (board codes, agents drawn as 10+id); ``agents``,
    ``bombs`` and ``flames`` are tuples in the simulator's order (bomb order decides
    conflicts); ``items`` is a tuple of ``(cell, code)`` pairs for power-ups still under wood.
    """

    __slots__ = ("config", "step_count", "board", "agents", "bombs", "flames", "items")

    def __init__(
        self,
        config: GameConfig,
        step_count: int,
        board: bytes,
        agents: tuple[AgentState, ...],
        bombs: tuple[Bomb, ...] = (),
        flames: tuple[Flame, ...] = (),
        items: tuple[tuple[int, int], ...] = (),
    ) -> None:
        self.config = config
        self.step_count = step_count
        self.board = board
        self.agents = agents
        self.bombs = bombs
        self.flames = flames
        self.items = items

    # Every field is immutable, so a clone only needs a new shell; it exists for callers that
    # want an object of their own (the tree search keeps references instead).
    def clone(self) -> State:
        new = State.__new__(State)
        new.config = self.config
        new.step_count = self.step_count
        new.board = self.board
        new.agents = self.agents
        new.bombs = self.bombs
        new.flames = self.flames
        new.items = self.items
        return new

    def replace(self, **fields: Any) -> State:
        new = self.clone()
        for key, value in fields.items():
            setattr(new, key, value)
        return new

    @property
    def board_size(self) -> int:
        return self.config.board_size

    def rc(self, cell: int) -> tuple[int, int]:
        """Flat cell index to ``(row, col)``."""
        return divmod(cell, self.config.board_size)

    def cell(self, row: int, col: int) -> int:
        return row * self.config.board_size + col

    def at(self, row: int, col: int) -> int:
        """Board code at ``(row, col)``."""
        return self.board[row * self.config.board_size + col]

    def alive_ids(self) -> list[int]:
        return [a.id for a in self.agents if a.alive]

    def board_rows(self) -> list[list[int]]:
        n = self.config.board_size
        return [list(self.board[r * n:(r + 1) * n]) for r in range(n)]

    def _key(self) -> tuple:
        return (self.config.name, self.step_count, self.board, self.agents, self.bombs,
                self.flames, self.items)

    def __eq__(self, other: object) -> bool:
        # The hash keys on the config's name (cheap); equality also compares the configs, so
        # two states that differ only in, say, a loaded max_steps are not equal.
        return (isinstance(other, State) and self._key() == other._key()
                and (self.config is other.config or self.config == other.config))

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        return (f"State({self.config.name}, step={self.step_count}, alive={self.alive_ids()}, "
                f"bombs={len(self.bombs)}, flames={len(self.flames)})")


# ----------------------------------------------------------------------------------------
# State JSON (the spec's exchange form)


def state_to_dict(state: State) -> dict[str, Any]:
    """The spec's state JSON, plus the optional keys ``board_size``, ``game_type``,
    ``max_steps`` and ``config`` (the registry name) so that a load needs no other input."""
    n = state.config.board_size
    rc = lambda p: [p // n, p % n]  # noqa: E731
    return {
        "config": state.config.name,
        "board_size": n,
        "game_type": int(state.config.game_type),
        "max_steps": state.config.max_steps,
        "step_count": state.step_count,
        "board": state.board_rows(),
        "agents": [
            {"id": a.id, "position": rc(a.position), "alive": a.alive, "ammo": a.ammo,
             "blast_strength": a.blast_strength, "can_kick": a.can_kick}
            for a in state.agents
        ],
        "bombs": [
            {"position": rc(b.position), "life": b.life, "blast_strength": b.blast_strength,
             "moving_direction": b.moving_direction or None, "owner": b.owner}
            for b in state.bombs
        ],
        "flames": [{"position": rc(f.position), "life": f.life,
                    **({"owners": owner_ids(f.owners)} if f.owners else {})}
                   for f in state.flames],
        "items": [[rc(p), code] for p, code in state.items],
    }


class StateFormatError(ValueError):
    """A state JSON (or reference saved state) that cannot describe a game."""


# Codes a true game state's board may hold: Fog (5) exists only in observations and
# AgentDummy (9) only as a teammate/enemy marker, never on a board.
_BOARD_CODES = frozenset(range(AGENT0 + 4)) - {FOG, AGENT_DUMMY}


def _int(value: Any, what: str, lo: int | None = None, hi: int | None = None) -> int:
    # bool is an int subclass; a True where a count belongs is a malformed file, not 1.
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise StateFormatError(f"{what} must be an integer, got {value!r}")
    value = int(value)
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        bounds = f"{lo if lo is not None else '-inf'}..{hi if hi is not None else 'inf'}"
        raise StateFormatError(f"{what} = {value} is outside {bounds}")
    return value


def _bool(value: Any, what: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise StateFormatError(f"{what} must be true or false, got {value!r}")
    return bool(value)


def _list(value: Any, what: str) -> list | tuple:
    if not isinstance(value, (list, tuple)):
        raise StateFormatError(f"{what} must be a list, got {type(value).__name__}")
    return value


def _entry(value: Any, what: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise StateFormatError(f"{what} must be an object, got {type(value).__name__}")
    return value


def _get(d: dict[str, Any], key: str, what: str) -> Any:
    try:
        return d[key]
    except KeyError:
        raise StateFormatError(f"{what} lacks key {key!r}") from None


def _infer_config(d: dict[str, Any], num_agents: int, n: int) -> GameConfig:
    name = d.get("config")
    if name is not None:
        try:
            cfg = get_config(name)
        except (ValueError, TypeError) as e:
            raise StateFormatError(str(e)) from None
    else:
        game_type = d.get("game_type")
        if game_type is not None:
            game_type = _int(game_type, "game_type")
            if game_type not in {int(t) for t in GameType}:
                raise StateFormatError(f"game_type {game_type} is not one of "
                                       f"{sorted(int(t) for t in GameType)}")
        candidates = [c for c in dict.fromkeys(CONFIGS.values())
                      if c.board_size == n and c.num_agents == num_agents
                      and (game_type is None or int(c.game_type) == game_type)]
        if not candidates:
            raise StateFormatError(
                f"no known config has a {n}x{n} board with {num_agents} agents"
                + (f" and game_type {game_type}" if game_type is not None else ""))
        cfg = candidates[0]
    if cfg.board_size != n:
        raise StateFormatError(f"config {cfg.name} has board size {cfg.board_size}, state has {n}")
    if "game_type" in d and d["game_type"] is not None \
            and _int(d["game_type"], "game_type") != int(cfg.game_type):
        raise StateFormatError(f"game_type {d['game_type']} disagrees with config {cfg.name} "
                               f"({int(cfg.game_type)})")
    max_steps = d.get("max_steps")
    if max_steps is not None and _int(max_steps, "max_steps", 1) != cfg.max_steps:
        cfg = dataclasses.replace(cfg, max_steps=int(max_steps))
    return cfg


def _position(value: Any, n: int, what: str) -> int:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise StateFormatError(f"{what}: position must be [row, col], got {value!r}")
    r = _int(value[0], f"{what}: row")
    c = _int(value[1], f"{what}: col")
    if not (0 <= r < n and 0 <= c < n):
        raise StateFormatError(f"{what}: position {[r, c]} is off the {n}x{n} board")
    return r * n + c


def _board(rows: Any) -> tuple[bytes, int]:
    rows = _list(rows, "board")
    n = len(rows)
    if n == 0 or any(not isinstance(row, (list, tuple)) or len(row) != n for row in rows):
        raise StateFormatError("board must be a non-empty square list of rows")
    board = bytearray(n * n)
    for r, row in enumerate(rows):
        for c, v in enumerate(row):
            v = _int(v, f"board[{r}][{c}]")
            if v not in _BOARD_CODES:
                raise StateFormatError(f"board[{r}][{c}] = {v} is not a code a game board holds")
            board[r * n + c] = v
    return bytes(board), n


def _agents(entries: Any, n: int) -> list[AgentState]:
    agents = []
    for i, a in enumerate(_list(entries, "agents")):
        what = f"agents[{i}]"
        a = _entry(a, what)
        aid = _int(a.get("id", i), f"{what}.id")
        if aid != i:
            raise StateFormatError(f"agents must be listed in id order; entry {i} has id {aid}")
        agents.append(AgentState(
            aid, _position(_get(a, "position", what), n, what),
            _bool(a.get("alive", True), f"{what}.alive"),
            _int(_get(a, "ammo", what), f"{what}.ammo", 0, MAX_AMMO),
            _int(_get(a, "blast_strength", what), f"{what}.blast_strength", 1),
            _bool(_get(a, "can_kick", what), f"{what}.can_kick")))
    return agents


def _bombs(entries: Any, n: int, num_agents: int) -> list[Bomb]:
    bombs = []
    for j, b in enumerate(_list(entries, "bombs")):
        what = f"bombs[{j}]"
        b = _entry(b, what)
        direction = b.get("moving_direction")
        direction = 0 if direction is None else _int(direction, f"{what}.moving_direction", 0, 4)
        life = _int(_get(b, "life", what), f"{what}.life")
        if not 1 <= life <= DEFAULT_BOMB_LIFE:
            raise StateFormatError(f"{what}.life = {life}: a bomb between steps has life "
                                   f"1..{DEFAULT_BOMB_LIFE} (at 0 it has exploded)")
        bombs.append(Bomb(_position(_get(b, "position", what), n, what), life,
                          _int(_get(b, "blast_strength", what), f"{what}.blast_strength", 1),
                          direction,
                          _int(_get(b, "owner", what), f"{what}.owner", 0, num_agents - 1)))
    return bombs


def _flames(entries: Any, n: int, num_agents: int) -> list[Flame]:
    flames = []
    for k, f in enumerate(_list(entries, "flames")):
        what = f"flames[{k}]"
        f = _entry(f, what)
        mask = 0
        for owner in _list(f.get("owners", []), f"{what}.owners"):
            bit = 1 << _int(owner, f"{what}.owners entry", 0, num_agents - 1)
            if mask & bit:
                raise StateFormatError(f"{what}.owners names agent {owner} twice")
            mask |= bit
        flames.append(Flame(_position(_get(f, "position", what), n, what),
                            _int(_get(f, "life", what), f"{what}.life", 0, NEW_FLAME_LIFE),
                            mask))
    return flames


def _items(entries: Any, n: int) -> list[tuple[int, int]]:
    items: dict[int, int] = {}
    for k, entry in enumerate(_list(entries, "items")):
        what = f"items[{k}]"
        if not isinstance(entry, (list, tuple)) or len(entry) != 2:
            raise StateFormatError(f"{what} must be [[row, col], code], got {entry!r}")
        cell = _position(entry[0], n, what)
        code = _int(entry[1], f"{what} code")
        if code not in POWERUPS:
            raise StateFormatError(f"{what} code {code} is not a power-up (6, 7 or 8)")
        if cell in items:
            raise StateFormatError(f"{what}: two hidden items on one cell")
        items[cell] = code
    return list(items.items())


def state_from_dict(d: dict[str, Any], config: str | GameConfig | None = None) -> State:
    """Load a state JSON object (as written by `state_to_dict` or by hand per the spec).

    The optional keys ``config`` (a registry name), ``board_size``, ``game_type`` and
    ``max_steps`` pick or check the config; an explicit ``config`` argument wins over them.
    Validates every field and that the board agrees with the lists, and raises
    `StateFormatError` naming the first problem."""
    if not isinstance(d, dict):
        raise StateFormatError(f"state JSON must be an object, got {type(d).__name__}")
    board, n = _board(_get(d, "board", "state JSON"))
    agents_in = _list(_get(d, "agents", "state JSON"), "agents")
    if "board_size" in d and _int(d["board_size"], "board_size") != n:
        raise StateFormatError(f"board_size {d['board_size']} disagrees with the board ({n})")
    if config is not None:
        try:
            cfg = get_config(config)
        except (ValueError, TypeError) as e:
            raise StateFormatError(str(e)) from None
        if cfg.board_size != n:
            raise StateFormatError(f"config {cfg.name} has board size {cfg.board_size}, "
                                   f"state has {n}")
    else:
        cfg = _infer_config(d, len(agents_in), n)
    if len(agents_in) != cfg.num_agents:
        raise StateFormatError(f"config {cfg.name} has {cfg.num_agents} agents, "
                               f"state has {len(agents_in)}")
    agents = _agents(agents_in, n)
    bombs = _bombs(d.get("bombs", []), n, len(agents))
    flames = _flames(d.get("flames", []), n, len(agents))
    items = _items(d.get("items", []), n)
    state = State(cfg, _int(d.get("step_count", 0), "step_count", 0), board, tuple(agents),
                  tuple(bombs), tuple(flames), tuple(items))
    problems = is_consistent(state)
    if problems:
        raise StateFormatError("inconsistent state (the board disagrees with the lists): "
                               + "; ".join(problems))
    return state


# ----------------------------------------------------------------------------------------
# The reference's saved state (``env.get_json_info()``): every value is itself a JSON string.


def _maybe_json(key: str, value: Any) -> Any:
    if not isinstance(value, str):
        return value
    try:
        return json.loads(value)
    except json.JSONDecodeError as e:
        raise StateFormatError(f"reference state: {key!r} is not valid JSON ({e})") from None


def state_from_reference_json(info: dict[str, Any],
                              config: str | GameConfig | None = None) -> State:
    """Load what the reference's ``get_json_info()`` returns (or a file it saved).

    Its agents carry ``agent_id``/``is_alive``, its bombs ``bomber_id`` and a
    ``moving_direction`` that is null or an action; values may be JSON strings (as the
    reference writes them) or already decoded. Raises `StateFormatError` on bad input."""
    if not isinstance(info, dict):
        raise StateFormatError(f"reference state must be an object, got {type(info).__name__}")
    info = {k: _maybe_json(k, v) for k, v in info.items()}
    agents = []
    for i, a in enumerate(_list(_get(info, "agents", "reference state"), "agents")):
        what = f"reference agents[{i}]"
        a = _entry(a, what)
        agents.append({"id": _int(_get(a, "agent_id", what), f"{what}.agent_id"),
                       "position": _get(a, "position", what),
                       "alive": _get(a, "is_alive", what), "ammo": _get(a, "ammo", what),
                       "blast_strength": _get(a, "blast_strength", what),
                       "can_kick": _get(a, "can_kick", what)})
    agents.sort(key=lambda a: a["id"])
    bombs = []
    for j, b in enumerate(_list(info.get("bombs", []), "bombs")):
        what = f"reference bombs[{j}]"
        b = _entry(b, what)
        bombs.append({"position": _get(b, "position", what), "life": _get(b, "life", what),
                      "blast_strength": _get(b, "blast_strength", what),
                      "moving_direction": b.get("moving_direction"),
                      "owner": _get(b, "bomber_id", what)})
    d = {
        "board": _get(info, "board", "reference state"),
        "step_count": info.get("step_count", 0),
        "agents": agents,
        "bombs": bombs,
        "flames": info.get("flames", []),
        "items": info.get("items", []),
    }
    if "board_size" in info:
        d["board_size"] = info["board_size"]
    if config is None and len(agents) == 4:
        # The reference's saved state does not say whether a 4-agent game is FFA or team.
        config = "ffa"
    return state_from_dict(d, config)


def is_consistent(state: State) -> list[str]:
    """Problems with a state's board agreeing with its lists (empty when consistent): each
    living agent is drawn on its own cell, each bomb not under a living agent is drawn as a
    bomb, each flame as flames, every agent, bomb or flames code on the board belongs to
    such an entry, and hidden items lie under wood or flames."""
    problems = []
    board = state.board
    rc = state.rc
    alive_at: dict[int, int] = {}
    for a in state.agents:
        if not a.alive:
            continue
        if a.position in alive_at:
            problems.append(f"agents {alive_at[a.position]} and {a.id} share {rc(a.position)}")
        alive_at[a.position] = a.id
        if board[a.position] != AGENT0 + a.id:
            problems.append(f"agent {a.id} at {rc(a.position)} but board shows "
                            f"{board[a.position]}")
    bomb_cells = set()
    for b in state.bombs:
        if b.position in bomb_cells:
            problems.append(f"two bombs at {rc(b.position)}")
        bomb_cells.add(b.position)
        if b.position not in alive_at and board[b.position] != BOMB:
            problems.append(f"bomb at {rc(b.position)} but board shows {board[b.position]}")
    flame_cells = {f.position for f in state.flames}
    for cell in flame_cells:
        if board[cell] != FLAMES:
            problems.append(f"flame at {rc(cell)} but board shows {board[cell]}")
    for cell, code in enumerate(board):
        if code >= AGENT0 and alive_at.get(cell) != code - AGENT0:
            problems.append(f"board shows agent {code - AGENT0} at {rc(cell)}, which is not "
                            f"that living agent's cell")
        elif code == BOMB and cell not in bomb_cells:
            problems.append(f"board shows a bomb at {rc(cell)} that the bomb list lacks")
        elif code == FLAMES and cell not in flame_cells:
            problems.append(f"board shows flames at {rc(cell)} that the flame list lacks")
    for cell, code in state.items:
        if board[cell] not in (WOOD, FLAMES):
            problems.append(f"hidden item {code} at {rc(cell)} lies under {board[cell]}, "
                            f"not wood or flames")
    return problems


__all__ = ["AgentState", "Bomb", "Flame", "State", "owner_ids", "StateFormatError", "state_to_dict",
           "state_from_dict", "state_from_reference_json", "is_consistent", "GameType"]
