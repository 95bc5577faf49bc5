"""The game state: a small immutable value, its JSON form, and the reference's saved-state form.

Positions are flat cell indices ``row * board_size + col`` inside the simulator (cheap to
compare, hash and use as board offsets); the JSON forms use ``[row, col]`` as the spec does.
"""
from __future__ import annotations

import json
from typing import Any, NamedTuple

from .config import GameConfig, get_config, CONFIGS
from .constants import AGENT0, BOMB, FLAMES, GameType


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
        return isinstance(other, State) and self._key() == other._key()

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
        "flames": [{"position": rc(f.position), "life": f.life} for f in state.flames],
        "items": [[rc(p), code] for p, code in state.items],
    }


class StateFormatError(ValueError):
    """A state JSON (or reference saved state) that cannot describe a game."""


def _infer_config(d: dict[str, Any], num_agents: int, n: int) -> GameConfig:
    name = d.get("config")
    if name is not None:
        cfg = get_config(name)
    else:
        game_type = d.get("game_type")
        candidates = [c for c in dict.fromkeys(CONFIGS.values())
                      if c.board_size == n and c.num_agents == num_agents
                      and (game_type is None or int(c.game_type) == int(game_type))]
        if not candidates:
            raise StateFormatError(
                f"no known config has a {n}x{n} board with {num_agents} agents"
                + (f" and game_type {game_type}" if game_type is not None else ""))
        cfg = candidates[0]
    if cfg.board_size != n:
        raise StateFormatError(f"config {cfg.name} has board size {cfg.board_size}, state has {n}")
    max_steps = d.get("max_steps")
    if max_steps is not None and int(max_steps) != cfg.max_steps:
        from dataclasses import replace
        cfg = replace(cfg, max_steps=int(max_steps))
    return cfg


def _position(value: Any, n: int, what: str) -> int:
    try:
        r, c = (int(v) for v in value)
    except (TypeError, ValueError):
        raise StateFormatError(f"{what}: position must be [row, col], got {value!r}") from None
    if not (0 <= r < n and 0 <= c < n):
        raise StateFormatError(f"{what}: position {[r, c]} is off the {n}x{n} board")
    return r * n + c


def state_from_dict(d: dict[str, Any], config: str | GameConfig | None = None) -> State:
    """Load a state JSON object (as written by `state_to_dict` or by hand per the spec).

    Validates what the step relies on and raises `StateFormatError` with the reason."""
    if not isinstance(d, dict):
        raise StateFormatError(f"state JSON must be an object, got {type(d).__name__}")
    try:
        rows = d["board"]
        agents_in = d["agents"]
    except KeyError as e:
        raise StateFormatError(f"state JSON lacks key {e.args[0]!r}") from None
    n = len(rows)
    if n == 0 or any(len(row) != n for row in rows):
        raise StateFormatError("board must be a non-empty square list of rows")
    if "board_size" in d and int(d["board_size"]) != n:
        raise StateFormatError(f"board_size {d['board_size']} disagrees with the board ({n})")
    cfg = get_config(config) if config is not None else _infer_config(d, len(agents_in), n)
    board = bytearray(n * n)
    for r, row in enumerate(rows):
        for c, v in enumerate(row):
            v = int(v)
            if not 0 <= v <= 13:
                raise StateFormatError(f"board[{r}][{c}] = {v} is not a board code")
            board[r * n + c] = v
    agents = []
    for i, a in enumerate(agents_in):
        aid = int(a.get("id", i))
        if aid != i:
            raise StateFormatError(f"agents must be listed in id order; entry {i} has id {aid}")
        agents.append(AgentState(aid, _position(a["position"], n, f"agent {aid}"),
                                 bool(a.get("alive", True)), int(a["ammo"]),
                                 int(a["blast_strength"]), bool(a["can_kick"])))
    bombs = []
    for b in d.get("bombs", ()):
        direction = b.get("moving_direction")
        direction = int(direction) if direction is not None else 0
        if not 0 <= direction <= 4:
            raise StateFormatError(f"bomb moving_direction {direction} is not null or 1..4")
        owner = int(b["owner"])
        if not 0 <= owner < len(agents):
            raise StateFormatError(f"bomb owner {owner} is not an agent")
        if int(b["life"]) < 1:
            raise StateFormatError(f"bomb life {b['life']} < 1: such a bomb has already exploded")
        bombs.append(Bomb(_position(b["position"], n, "bomb"), int(b["life"]),
                          int(b["blast_strength"]), direction, owner))
    flames = tuple(Flame(_position(f["position"], n, "flame"), int(f["life"]))
                   for f in d.get("flames", ()))
    items = tuple((_position(p, n, "item"), int(code)) for p, code in d.get("items", ()))
    return State(cfg, int(d.get("step_count", 0)), bytes(board), tuple(agents), tuple(bombs),
                 flames, items)


# ----------------------------------------------------------------------------------------
# The reference's saved state (``env.get_json_info()``): every value is itself a JSON string.


def _maybe_json(value: Any) -> Any:
    return json.loads(value) if isinstance(value, str) else value


def state_from_reference_json(info: dict[str, Any],
                              config: str | GameConfig | None = None) -> State:
    """Load what the reference's ``get_json_info()`` returns (or a file it saved).

    Its agents carry ``agent_id``/``is_alive``, its bombs ``bomber_id``; values may be JSON
    strings (as the reference writes them) or already decoded."""
    info = {k: _maybe_json(v) for k, v in info.items()}
    agents = [
        {"id": int(a["agent_id"]), "position": a["position"], "alive": bool(a["is_alive"]),
         "ammo": a["ammo"], "blast_strength": a["blast_strength"], "can_kick": a["can_kick"]}
        for a in sorted(info["agents"], key=lambda a: int(a["agent_id"]))
    ]
    d = {
        "board": info["board"],
        "step_count": int(info.get("step_count", 0)),
        "agents": agents,
        "bombs": [{"position": b["position"], "life": b["life"],
                   "blast_strength": b["blast_strength"],
                   "moving_direction": b.get("moving_direction"), "owner": b["bomber_id"]}
                  for b in info.get("bombs", [])],
        "flames": info.get("flames", []),
        "items": info.get("items", []),
    }
    if "board_size" in info:
        d["board_size"] = int(info["board_size"])
    if config is None and len(agents) == 4:
        # The reference's saved state does not say whether a 4-agent game is FFA or team.
        config = "ffa"
    return state_from_dict(d, config)


def is_consistent(state: State) -> list[str]:
    """Problems with a state's board agreeing with its lists (empty when consistent)."""
    problems = []
    board = state.board
    for a in state.agents:
        if a.alive and board[a.position] != AGENT0 + a.id:
            problems.append(f"agent {a.id} at {state.rc(a.position)} but board shows "
                            f"{board[a.position]}")
    alive_cells = {a.position for a in state.agents if a.alive}
    for b in state.bombs:
        if b.position not in alive_cells and board[b.position] != BOMB:
            problems.append(f"bomb at {state.rc(b.position)} but board shows {board[b.position]}")
    for f in state.flames:
        if board[f.position] != FLAMES:
            problems.append(f"flame at {state.rc(f.position)} but board shows "
                            f"{board[f.position]}")
    return problems


__all__ = ["AgentState", "Bomb", "Flame", "State", "StateFormatError", "state_to_dict",
           "state_from_dict", "state_from_reference_json", "is_consistent", "GameType"]
