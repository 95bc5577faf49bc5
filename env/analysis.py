"""Exact suicide analysis: how likely is an agent that has just laid a bomb and then moves
uniformly at random to die in its own blast?

The model (the paper's, with the spec's timing):

* The agent stands on the bomb it has just laid. A bomb laid during step t shows life 9 after
  step t and explodes during step t+9, after that step's moves, so the agent gets exactly
  ``life`` moves (9 for a fresh bomb) before the blast.
* Each move is drawn uniformly from the 5 non-bomb actions (stop, up, down, left, right).
* Moves follow the real movement rules with everything else static: a move off the board or
  into rigid or wood is a stay; other agents (who stand still) and other bombs block; after
  leaving its bomb's cell the agent cannot walk back onto it (it cannot kick, as at the start
  of a game). Power-ups and flames are passable and change nothing (all else static).
* The blast is the real explosion of that one bomb: its cell plus up to ``strength - 1``
  cells in each direction; a ray stops at the edge, before rigid, and after the first wood.
  Other bombs do not chain (static).

The agent survives when its cell after the last move is outside the blast. The dynamic
programme counts, exactly and in integers, how many of the ``5**moves`` action sequences end
in each cell; the probability is a `fractions.Fraction` of those counts. Since the agent can
never return to its bomb's cell once it has left, its cell alone is the DP state.
"""
from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import Callable, Iterable

import numpy as np

from .board import new_game
from .config import GameConfig, get_config
from .constants import AGENT0, DEFAULT_BOMB_LIFE, KICK, RIGID, WOOD
from .rules import neighbors
from .state import AgentState, Bomb, State

NUM_MOVES = 5  # stop, up, down, left, right


@dataclass(frozen=True)
class SuicideResult:
    """The exact outcome for one agent and its bomb."""

    agent_id: int
    bomb_cell: int
    strength: int
    moves: int
    """Moves the agent makes before the blast (the bomb's life)."""
    blast: frozenset[int]
    """Cells the blast covers."""
    counts: tuple[int, ...]
    """Per cell: how many of the ``5**moves`` sequences end there."""
    board_size: int

    @property
    def total(self) -> int:
        return NUM_MOVES ** self.moves

    @property
    def deaths(self) -> int:
        return sum(self.counts[c] for c in self.blast)

    @property
    def survivors(self) -> int:
        return self.total - self.deaths

    @property
    def p_death(self) -> Fraction:
        return Fraction(self.deaths, self.total)

    def arrival(self, cell: int) -> Fraction:
        return Fraction(self.counts[cell], self.total)


def blast_cells(board: bytes, n: int, cell: int, strength: int) -> frozenset[int]:
    """The cells one bomb's explosion flames (rays stop before rigid, after wood)."""
    nb = neighbors(n)
    flamed = {cell}
    for direction in (1, 2, 3, 4):
        c = cell
        for _ in range(strength - 1):
            c = nb[c][direction]
            if c < 0 or board[c] == RIGID:
                break
            flamed.add(c)
            if board[c] == WOOD:
                break
    return frozenset(flamed)


def arrival_counts(board: bytes, n: int, start: int, moves: int,
                   blocked: Iterable[int] = ()) -> list[int]:
    """How many of the ``5**moves`` action sequences from ``start`` (the bomb's cell) end in
    each cell. ``blocked`` cells (other agents, other bombs) act as walls; the start cell
    becomes one as soon as the agent has left it."""
    nb = neighbors(n)
    closed = bytearray(n * n)
    for c in range(n * n):
        if board[c] in (RIGID, WOOD):
            closed[c] = 1
    for c in blocked:
        closed[c] = 1
    closed[start] = 0
    # For each cell, the cell each of the 5 actions leads to (a blocked move is a stay).
    # Moving onto `start` is never possible: the agent is either on it or has left it.
    succ = []
    for c in range(n * n):
        row = []
        for a in range(NUM_MOVES):
            t = nb[c][a]
            row.append(c if a == 0 or t < 0 or closed[t] or t == start else t)
        succ.append(row)
    counts = {start: 1}
    for _ in range(moves):
        nxt: dict[int, int] = {}
        for c, k in counts.items():
            for t in succ[c]:
                nxt[t] = nxt.get(t, 0) + k
        counts = nxt
    out = [0] * (n * n)
    for c, k in counts.items():
        out[c] = k
    return out


def suicide_after_bomb(state: State, agent_id: int) -> SuicideResult:
    """The exact result for ``agent_id`` laying a bomb where it stands in ``state`` (with its
    current blast strength and 9 moves), or, when a bomb already lies under it, for that
    bomb (its strength, and as many moves as its life)."""
    if not 0 <= agent_id < len(state.agents):
        raise ValueError(f"agent {agent_id} is not in this state ({len(state.agents)} agents)")
    agent = state.agents[agent_id]
    if not agent.alive:
        raise ValueError(f"agent {agent_id} is dead")
    n = state.config.board_size
    cell = agent.position
    own = next((b for b in state.bombs if b.position == cell), None)
    strength, moves = ((own.blast_strength, own.life) if own is not None
                       else (agent.blast_strength, DEFAULT_BOMB_LIFE))
    blocked = [a.position for a in state.agents if a.alive and a.id != agent_id]
    blocked += [b.position for b in state.bombs if b.position != cell]
    counts = arrival_counts(state.board, n, cell, moves, blocked)
    return SuicideResult(agent_id, cell, strength, moves,
                         blast_cells(state.board, n, cell, strength), tuple(counts), n)


def model_notes(state: State, agent_id: int) -> list[str]:
    """Ways in which ``state`` goes beyond the static model (said in the CLI output)."""
    notes = []
    agent = state.agents[agent_id]
    if agent.can_kick:
        notes.append(f"agent {agent_id} can kick; the model does not let it walk back onto "
                     "(kick) its bomb")
    if KICK in state.board:
        notes.append("a kick power-up is on the board; picking it up is not modelled")
    others = [b for b in state.bombs if b.position != agent.position]
    if others:
        notes.append(f"{len(others)} other bomb(s) are treated as static walls (no chain, "
                     "no explosion)")
    if state.flames:
        notes.append("flames are treated as passages (all else static)")
    return notes


# -- averages over random boards -------------------------------------------------------


@dataclass(frozen=True)
class BoardSummary:
    config: str
    boards: int
    seed: int
    results: tuple[SuicideResult, ...]
    """One per (board, agent), boards in order, agents by id."""

    @property
    def mean(self) -> Fraction:
        return sum((r.p_death for r in self.results), Fraction(0)) / len(self.results)

    def probabilities(self) -> np.ndarray:
        return np.array([float(r.p_death) for r in self.results])


def random_boards(config: str | GameConfig, boards: int, seed: int,
                  on_board: Callable[[], None] | None = None) -> BoardSummary:
    """Every agent of ``boards`` fresh boards (drawn from one generator seeded with ``seed``)
    lays a bomb at its start; the exact result for each, the others standing still.
    ``on_board()`` is called after each board (progress)."""
    cfg = get_config(config)
    if boards < 1:
        raise ValueError("boards must be at least 1")
    rng = np.random.default_rng(seed)
    results = []
    for _ in range(boards):
        state = new_game(cfg, rng)
        results.extend(suicide_after_bomb(state, a.id) for a in state.agents)
        if on_board is not None:
            on_board()
    return BoardSummary(cfg.name, boards, seed, tuple(results))


# -- the paper's corridor --------------------------------------------------------------

CORRIDOR_ROW = 5
CORRIDOR_STRENGTH = 10


def corridor_state(exit_col: int = 8) -> State:
    """The paper's corridor on an 11x11 (``ffa``) board: row 5, cells 0..9, is a 1-wide
    passage between wood, cell 10 is rigid, and the only way out is the passage one cell up
    from ``exit_col``. Agent 0 stands at cell 0 on its just-laid strength-10 bomb, which
    burns cells 0..9 of the row; the other agents are dead."""
    cfg = get_config("ffa")
    n = cfg.board_size
    if not 1 <= exit_col <= 9:
        raise ValueError("exit_col must be in 1..9 (a cell of the corridor other than the bomb's)")
    board = bytearray([WOOD] * (n * n))
    row = CORRIDOR_ROW * n
    for c in range(10):
        board[row + c] = 0
    board[row + 10] = RIGID
    board[row - n + exit_col] = 0
    start = row
    board[start] = AGENT0
    agents = [AgentState(0, start, True, 0, CORRIDOR_STRENGTH, False)]
    agents += [AgentState(i, 0, False, 1, 2, False) for i in range(1, cfg.num_agents)]
    bomb = Bomb(start, DEFAULT_BOMB_LIFE, CORRIDOR_STRENGTH, 0, 0)
    return State(cfg, 1, bytes(board), tuple(agents), (bomb,), (), ())


CORRIDOR_GEOMETRY = (
    "A bomb laid during step t explodes during step t+9, after that step's moves, so the "
    "agent gets exactly 9 moves. The strength-10 bomb on cell 0 burns cells 0..9 of the "
    "corridor. With the exit one cell up from cell 9 (the paper's drawing) the escape needs "
    "9 moves right and 1 up = 10 moves, so no sequence survives under these rules. With the "
    "exit one cell up from cell 8 it needs exactly 9 (8 right, then up), and exactly one "
    "sequence survives: the paper's point. We therefore use the exit above cell 8."
)


# -- text output -----------------------------------------------------------------------


def render_arrivals(state: State, result: SuicideResult) -> str:
    """The board, and beside it each cell's arrival probability in percent (``*`` marks
    cells in the blast; walls and unreachable cells keep their board character)."""
    from .ascii import CODE_TO_CHAR

    n = result.board_size
    board_lines = []
    prob_lines = []
    for r in range(n):
        chars = []
        probs = []
        for c in range(n):
            cell = r * n + c
            code = state.board[cell]
            ch = CODE_TO_CHAR.get(code, "?")
            if cell == result.bomb_cell:
                ch = "B"
            chars.append(ch)
            k = result.counts[cell]
            mark = "*" if cell in result.blast else " "
            if k:
                pct = 100 * k / result.total
                # Keep rare but possible arrivals (the corridor's one survivor) visible.
                probs.append(f"{pct:5.1f}{mark}" if pct >= 0.05 else f"{'>0':>5}{mark}")
            else:
                probs.append(f"{ch:>5}{mark}")
        board_lines.append(" ".join(chars))
        prob_lines.append("".join(probs))
    return "\n".join(f"{b}    {p}" for b, p in zip(board_lines, prob_lines))


def describe(state: State, result: SuicideResult) -> str:
    """A short report for one agent: the exact probability, the counts and the board."""
    r, c = divmod(result.bomb_cell, result.board_size)
    p = result.p_death
    lines = [
        f"agent {result.agent_id} at ({r},{c}), bomb strength {result.strength}, "
        f"{result.moves} random moves among 5 (stop/up/down/left/right)",
        f"P(dies in its own blast) = {p.numerator}/{p.denominator} = {float(p):.6f}",
        f"surviving sequences: {result.survivors} of 5^{result.moves} = {result.total}",
    ]
    for note in model_notes(state, result.agent_id):
        lines.append(f"note: {note}")
    lines.append("board (B = the bomb)   arrival probability in % after the last move "
                 "(* = in the blast)")
    lines.append(render_arrivals(state, result))
    return "\n".join(lines)


def describe_boards(summary: BoardSummary, show_boards: int = 0) -> str:
    """The average over random boards, exact and as a decimal, with its spread; then the
    arrival maps of every agent on the first ``show_boards`` boards."""
    p = summary.probabilities()
    mean = summary.mean
    by_corner: dict[tuple[int, int], list[float]] = {}
    for r, prob in zip(summary.results, p):
        by_corner.setdefault(divmod(r.bomb_cell, r.board_size), []).append(float(prob))
    lines = [
        f"config {summary.config}: {summary.boards} random boards (seed {summary.seed}), every "
        "agent lays a bomb at its start and then takes 9 uniformly random moves among 5",
        f"mean P(dies in its own blast) = {float(mean):.6f}  (exact: {mean.numerator}/"
        f"{mean.denominator})",
        f"over {len(p)} (board, agent) pairs: std {p.std():.4f}, min {p.min():.4f}, "
        f"median {float(np.median(p)):.4f}, max {p.max():.4f}",
        "mean by start cell: " + ", ".join(f"{rc} {np.mean(v):.4f} (n={len(v)})"
                                           for rc, v in sorted(by_corner.items())),
    ]
    if show_boards > 0:
        # The boards are redrawn from the same seed: the summary keeps results, not states.
        rng = np.random.default_rng(summary.seed)
        cfg = get_config(summary.config)
        for i in range(min(show_boards, summary.boards)):
            state = new_game(cfg, rng)
            for a in state.agents:
                lines += ["", f"board {i}:", describe(state, suicide_after_bomb(state, a.id))]
    return "\n".join(lines)


def describe_corridor() -> str:
    """Both corridor geometries, the one the paper drew and the one that makes its point."""
    import textwrap

    parts = [textwrap.fill(CORRIDOR_GEOMETRY, 88), ""]
    for exit_col in (9, 8):
        state = corridor_state(exit_col)
        res = suicide_after_bomb(state, 0)
        parts.append(f"exit one cell up from cell {exit_col}: {res.survivors} of 5^9 = "
                     f"{res.total} sequences survive")
    state = corridor_state(8)
    parts += ["", "the geometry used (exit above cell 8):", describe(state,
                                                                     suicide_after_bomb(state, 0))]
    return "\n".join(parts)


def load_state_file(path: str) -> State:
    """A state JSON file, in the spec's form or the reference's ``get_json_info()`` form."""
    import json

    from .state import state_from_dict, state_from_reference_json

    with open(path, encoding="utf-8") as f:
        data = json.load(f)
    agents = data.get("agents") if isinstance(data, dict) else None
    if isinstance(agents, str) or (isinstance(agents, list) and agents
                                   and isinstance(agents[0], dict) and "agent_id" in agents[0]):
        return state_from_reference_json(data)
    return state_from_dict(data)


__all__ = ["BoardSummary", "CORRIDOR_GEOMETRY", "SuicideResult", "arrival_counts",
           "blast_cells", "corridor_state", "describe", "describe_boards", "describe_corridor",
           "load_state_file", "model_notes", "random_boards",
           "render_arrivals", "suicide_after_bomb"]
