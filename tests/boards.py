"""ASCII-art game states for rule tests.

A test draws the board with the `env.ascii` legend (``.`` passage, ``#`` rigid, ``+`` wood,
``b`` bomb, ``*`` flames, ``e``/``r``/``k`` power-ups, ``0``-``3`` living agents) and gives
every detail the picture cannot show explicitly: agent abilities, each bomb's life, strength,
direction and owner, each flame's life, and the power-ups hidden under wood. `make_state`
refuses a picture that disagrees with those details, so a typo fails loudly instead of
quietly testing something else.

    s = make_state('''
        . . . .
        . 0 b .
        . . . 1
        . . . .
    ''', agents={0: dict(can_kick=True)}, bombs=[bomb(1, 2, life=3, owner=1)])
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping, NamedTuple, Sequence

from env.ascii import board_to_text, text_to_board
from env.config import GameConfig, get_config
from env.constants import AGENT0, BOMB, EXTRA_BOMB, FLAMES, INCR_RANGE, KICK, WOOD, GameType
from env.rules import StepResult, step
from env.state import AgentState, Bomb, Flame, State, is_consistent

_ITEM_CODES = {"e": EXTRA_BOMB, "r": INCR_RANGE, "k": KICK,
               EXTRA_BOMB: EXTRA_BOMB, INCR_RANGE: INCR_RANGE, KICK: KICK}


class BombSpec(NamedTuple):
    row: int
    col: int
    life: int
    strength: int
    direction: int
    owner: int


class FlameSpec(NamedTuple):
    row: int
    col: int
    life: int
    owners: tuple[int, ...] = ()


def bomb(row: int, col: int, *, life: int = 9, strength: int = 2, direction: int = 0,
         owner: int = 0) -> BombSpec:
    """A bomb at ``(row, col)`` with internal life (9 right after it was laid)."""
    return BombSpec(row, col, life, strength, direction, owner)


def flame(row: int, col: int, life: int = 2, owners: Iterable[int] = ()) -> FlameSpec:
    """A flame at ``(row, col)`` with internal life (2 when new), made by the bombs of
    ``owners`` (none: unknown)."""
    return FlameSpec(row, col, life, tuple(owners))


def small_config(n: int, num_agents: int, game_type: GameType = GameType.FFA,
                max_steps: int = 800) -> GameConfig:
    """A config for a small drawn board: the step only reads the board size, the blast cap,
    the game type and max_steps, so rule tests need not draw 8x8 or 11x11 boards."""
    return GameConfig(f"test{n}x{n}", n, 0, 0, 0, num_agents, game_type, max_steps)


def make_state(picture: str, *, config: str | GameConfig | None = None,
               agents: Mapping[int, Mapping[str, Any]] | None = None,
               dead: Mapping[int, tuple[int, int]] | None = None,
               bombs: Sequence[BombSpec] = (),
               flames: Sequence[FlameSpec] | None = None,
               items: Mapping[tuple[int, int], str | int] | None = None,
               step_count: int = 0) -> State:
    """Build a `State` from a drawn board plus the details the drawing cannot show.

    ``agents``: per-id overrides of ``ammo``/``blast_strength``/``can_kick`` (defaults 1, 2,
    False). ``dead``: ids of dead agents with the cell they died on (not drawn). ``bombs``:
    in list order (which decides conflicts); each must lie on a ``b`` cell or under a drawn
    agent, and every ``b`` needs one. ``flames``: in list order; when omitted every ``*`` cell
    gets one new flame (life 2). ``items``: power-ups hidden under ``+`` (or ``*``) cells.
    Without ``config`` an FFA config of the drawn size is used."""
    board, n = text_to_board(picture)
    board = bytearray(board)
    drawn = {board[p] - AGENT0: p for p in range(n * n) if board[p] >= AGENT0}
    dead = dict(dead or {})
    ids = sorted(set(drawn) | set(dead))
    if ids != list(range(len(ids))):
        raise ValueError(f"agents must be 0..k-1 (drawn or dead), got {ids}")
    if set(drawn) & set(dead):
        raise ValueError(f"agents {sorted(set(drawn) & set(dead))} are drawn and dead")
    cfg = get_config(config) if config is not None else small_config(n, len(ids))
    if cfg.board_size != n or cfg.num_agents != len(ids):
        raise ValueError(f"config {cfg.name} is {cfg.board_size}x{cfg.board_size} with "
                         f"{cfg.num_agents} agents; the picture is {n}x{n} with {len(ids)}")
    cell = lambda r, c: r * n + c  # noqa: E731

    overrides = dict(agents or {})
    agent_list = []
    for i in ids:
        o = dict(overrides.pop(i, {}))
        pos = drawn[i] if i in drawn else cell(*dead[i])
        agent_list.append(AgentState(i, pos, i in drawn, o.pop("ammo", 1),
                                     o.pop("blast_strength", 2), o.pop("can_kick", False)))
        if o:
            raise ValueError(f"unknown agent fields {sorted(o)}")
    if overrides:
        raise ValueError(f"overrides for agents not on the picture: {sorted(overrides)}")

    bomb_list = [Bomb(cell(b.row, b.col), b.life, b.strength, b.direction, b.owner)
                 for b in bombs]
    bomb_cells = {b.position for b in bomb_list}
    drawn_bombs = {p for p in range(n * n) if board[p] == BOMB}
    under_agents = bomb_cells - drawn_bombs
    if not drawn_bombs <= bomb_cells or not under_agents <= set(drawn.values()):
        raise ValueError("every 'b' needs a bomb spec and every bomb spec needs a 'b' or an "
                         "agent on its cell")

    drawn_flames = [p for p in range(n * n) if board[p] == FLAMES]
    if flames is None:
        flame_list = [Flame(p, 2) for p in drawn_flames]
    else:
        flame_list = [Flame(cell(f.row, f.col), f.life, sum(1 << o for o in set(f.owners)))
                      for f in flames]
        if {f.position for f in flame_list} != set(drawn_flames):
            raise ValueError("flame specs must cover exactly the '*' cells")

    item_list = []
    for (r, c), code in (items or {}).items():
        if board[cell(r, c)] not in (WOOD, FLAMES):
            raise ValueError(f"hidden item at {(r, c)} must be under '+' or '*'")
        item_list.append((cell(r, c), _ITEM_CODES[code]))

    state = State(cfg, step_count, bytes(board), tuple(agent_list), tuple(bomb_list),
                  tuple(flame_list), tuple(sorted(item_list)))
    problems = is_consistent(state)
    if problems:
        raise ValueError(f"inconsistent test state: {problems}")
    return state


def draw(n: int, cells: Mapping[tuple[int, int], str] | None = None, fill: str = ".") -> str:
    """An ``n`` x ``n`` picture of ``fill`` with a few cells drawn (for 8x8 and 11x11 boards,
    where drawing every passage would bury the cells that matter)."""
    rows = [[fill] * n for _ in range(n)]
    for (r, c), ch in (cells or {}).items():
        rows[r][c] = ch
    return "\n".join(" ".join(row) for row in rows)


def picture(state: State) -> str:
    """The board as rows of legend characters separated by spaces, for exact comparison
    with a drawn expectation (`normalize` it first)."""
    n = state.config.board_size
    return normalize(board_to_text(state.board, n))


def normalize(text: str) -> str:
    """A drawn board with indentation, blank lines and spaces removed."""
    return "\n".join(line.replace(" ", "") for line in text.strip().splitlines()
                     if line.strip())


def pos(state: State, agent_id: int) -> tuple[int, int]:
    """An agent's ``(row, col)``."""
    return state.rc(state.agents[agent_id].position)


def bombs_rc(state: State) -> list[tuple[tuple[int, int], int, int, int, int]]:
    """Bombs as ``((row, col), life, strength, direction, owner)`` in list order."""
    return [(state.rc(b.position), b.life, b.blast_strength, b.moving_direction, b.owner)
            for b in state.bombs]


def flames_rc(state: State) -> list[tuple[tuple[int, int], int]]:
    """Flames as ``((row, col), life)`` in list order."""
    return [(state.rc(f.position), f.life) for f in state.flames]


def run(state: State, joint_actions: Iterable[Sequence[int]]) -> StepResult:
    """Step through several joint actions; the last step's result."""
    result = None
    for actions in joint_actions:
        result = step(state, actions)
        state = result.state
    if result is None:
        raise ValueError("run needs at least one joint action")
    return result
