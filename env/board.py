"""Board generation from a seeded ``numpy.random.Generator`` (the reference's procedure:
mirrored walls, breathing room at the corners, wood lanes in 4-player games, the
reachability check, power-ups only under wood).

Resetting is on the hot path of training (random-play episodes last a few dozen steps), so
everything that depends only on the config and the start corners (the empty board, the
wall candidates as mirror pairs, bit masks) is computed once per layout and cached, and a
game draws all its walls with one ``rng.permutation`` call: picking a mirror pair uniformly
without replacement, again and again, is the same as taking a uniform permutation's prefix.
The reachability check is a flood fill over Python-int bitboards.
"""
from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from .config import GameConfig, get_config
from .constants import AGENT0, DEFAULT_BLAST_STRENGTH, EXTRA_BOMB, INCR_RANGE, KICK, PASSAGE, \
    RIGID, WOOD
from .state import AgentState, State

MAX_INACCESSIBLE_PASSAGES = 4
_ITEM_CODES = (EXTRA_BOMB, INCR_RANGE, KICK)


def corners(n: int) -> list[tuple[int, int]]:
    """Start cells in the reference's agent order: top-left, bottom-left, bottom-right,
    top-right."""
    return [(1, 1), (n - 2, 1), (n - 2, n - 2), (1, n - 2)]


def default_starts(cfg: GameConfig) -> list[tuple[int, int]]:
    n = cfg.board_size
    if cfg.num_agents == 2:
        return [(1, 1), (n - 2, n - 2)]
    return corners(n)


def _breathing_room(n: int, corner: tuple[int, int]) -> list[tuple[int, int]]:
    """The two cells along each wall-side from a corner start, kept free of walls."""
    r, c = corner
    dr = 1 if r == 1 else -1
    dc = 1 if c == 1 else -1
    return [(r, c + dc), (r, c + 2 * dc), (r + dr, c), (r + 2 * dr, c)]


class _Layout(NamedTuple):
    """What a config and its start corners fix before any random draw."""

    base: bytes
    """The board with the agents drawn and the wood lanes laid, all else Passage."""
    pairs: tuple[tuple[int, int], ...]
    """Mirror pairs ``(r*n+c, c*n+r)``, r < c, of the cells that may get a wall."""
    pair_bits: tuple[int, ...]
    """Each pair as a bitboard (bit ``cell`` set for both cells)."""
    rigid_pairs: int
    wood_pairs: int
    lanes: tuple[int, ...]
    """Wood-lane cells (4-player games), laid on every board."""
    passage_bits: int
    """Cells that are Passage on ``base``."""
    last_start_bit: int
    """The reachability check's flood-fill origin: the last agent's start."""
    agents: tuple[AgentState, ...]


@lru_cache(maxsize=None)
def _layout(cfg: GameConfig, starts: tuple[tuple[int, int], ...]) -> _Layout:
    n = cfg.board_size
    board = bytearray(n * n)
    # Walls come in mirror pairs about the main diagonal, so every cell kept free is kept
    # free together with its mirror (this only matters for mini's off-diagonal corners).
    keep = set()
    for i, (r, c) in enumerate(starts):
        board[r * n + c] = AGENT0 + i
        keep.add((r, c))
        keep.update(_breathing_room(n, (r, c)))
    keep |= {(c, r) for r, c in keep}
    lanes = []
    if cfg.num_agents == 4:
        for i in range(4, n - 4):
            for r, c in ((1, i), (n - i - 1, 1), (n - 2, n - i - 1), (n - i - 1, n - 2)):
                board[r * n + c] = WOOD
                lanes.append(r * n + c)
    lane_set = set(lanes)
    # Sorted so that a seed picks the same cells on every Python (sets have no stable order).
    pairs = tuple((r * n + c, c * n + r) for r in range(n) for c in range(r + 1, n)
                  if (r, c) not in keep and r * n + c not in lane_set)
    # The reference lays walls two at a time while its count is positive.
    rigid_pairs = max(0, (cfg.num_rigid + 1) // 2)
    wood_pairs = max(0, (cfg.num_wood - len(lanes) + 1) // 2)
    if rigid_pairs + wood_pairs > len(pairs):
        raise ValueError(f"config {cfg.name}: {2 * (rigid_pairs + wood_pairs)} walls do not fit "
                         f"in the {2 * len(pairs)} cells that may hold one")
    passage_bits = sum(1 << cell for cell, code in enumerate(board) if code == PASSAGE)
    last_r, last_c = starts[-1]
    agents = tuple(AgentState(i, r * n + c, True, 1, DEFAULT_BLAST_STRENGTH, False)
                   for i, (r, c) in enumerate(starts))
    return _Layout(bytes(board), pairs, tuple((1 << a) | (1 << b) for a, b in pairs),
                   rigid_pairs, wood_pairs, tuple(lanes), passage_bits,
                   1 << (last_r * n + last_c), agents)


@lru_cache(maxsize=None)
def _shift_masks(n: int) -> tuple[int, int]:
    """Bitboards of every cell but column 0 and every cell but column n-1: a shift by one
    bit that wraps into the next row lands in exactly those columns."""
    not_first = not_last = 0
    for cell in range(n * n):
        if cell % n:
            not_first |= 1 << cell
        if cell % n != n - 1:
            not_last |= 1 << cell
    return not_first, not_last


def _reach(start_bits: int, open_bits: int, n: int) -> int:
    """Cells a flood fill through ``open_bits`` reaches from ``start_bits`` (bitboards)."""
    not_first, not_last = _shift_masks(n)
    reach = start_bits
    while True:
        grown = (reach | ((reach << 1) & not_first) | ((reach >> 1) & not_last)
                 | (reach << n) | (reach >> n)) & open_bits
        if grown == reach:
            return reach
        reach = grown


def inaccessible_passages(board: np.ndarray | bytes, start: tuple[int, int]) -> int:
    """Passages that a flood fill through non-rigid cells from ``start`` cannot reach
    (``board`` as an n x n array or flat bytes)."""
    flat = board.tobytes() if isinstance(board, np.ndarray) else bytes(board)
    n = int(round(len(flat) ** 0.5))
    rigid = passage = 0
    for cell, code in enumerate(flat):
        if code == RIGID:
            rigid |= 1 << cell
        elif code == PASSAGE:
            passage |= 1 << cell
    full = (1 << (n * n)) - 1
    reach = _reach(1 << (start[0] * n + start[1]), full & ~rigid, n)
    return (passage & ~reach).bit_count()


def make_board(cfg: GameConfig, rng: np.random.Generator,
               starts: list[tuple[int, int]]) -> tuple[bytes, list[int]]:
    """Lay walls until at most 4 passages are unreachable from the last agent's start.

    Returns the flat board and its wood cells (lanes first, then in the order laid)."""
    return _lay_walls(_layout(cfg, tuple(starts)), cfg.board_size, rng)


def _lay_walls(lay: _Layout, n: int, rng: np.random.Generator) -> tuple[bytes, list[int]]:
    """`make_board` on a cached layout: the first pairs of a permutation become rigid, the
    next ones wood; redrawn while the reachability check fails."""
    full = (1 << (n * n)) - 1
    pairs, pair_bits = lay.pairs, lay.pair_bits
    split = lay.rigid_pairs
    end = split + lay.wood_pairs
    while True:
        order = rng.permutation(len(pairs)).tolist()
        rigid = wood = 0
        for k in order[:split]:
            rigid |= pair_bits[k]
        for k in order[split:end]:
            wood |= pair_bits[k]
        passages = lay.passage_bits & ~(rigid | wood)
        reach = _reach(lay.last_start_bit, full & ~rigid, n)
        if (passages & ~reach).bit_count() <= MAX_INACCESSIBLE_PASSAGES:
            break
    board = bytearray(lay.base)
    wood_cells = list(lay.lanes)
    for k in order[:split]:
        a, b = pairs[k]
        board[a] = board[b] = RIGID
    for k in order[split:end]:
        a, b = pairs[k]
        board[a] = board[b] = WOOD
        wood_cells += pairs[k]
    return bytes(board), wood_cells


def make_items(cfg: GameConfig, wood: list[int],
               rng: np.random.Generator) -> tuple[tuple[int, int], ...]:
    """Hide power-ups under distinct wood cells, each type uniform among the three; returns
    ``(cell, code)`` pairs."""
    count = min(cfg.num_items, len(wood))
    if count == 0:
        return ()
    # One numpy call for everything: a random key per wood cell (the ``count`` smallest keys
    # pick distinct cells uniformly), then one uniform per item for its type. u < 1 makes
    # int(3 * u) < 3 exactly in IEEE doubles.
    u = rng.random(len(wood) + count).tolist()
    picks = sorted(range(len(wood)), key=u.__getitem__)[:count]
    return tuple((wood[p], _ITEM_CODES[int(3 * k)]) for p, k in zip(picks, u[len(wood):]))


START_LAYOUTS = ("adjacent", "anti-diagonal", "main-diagonal")
"""How two agents' start corners lie to each other: along one wall (``adjacent``: the short
way round), or across the board, on the diagonal through the top-left corner
(``main-diagonal``, (1, 1) and (n-2, n-2), where `OneVsOne-v0` always starts) or the other
one (``anti-diagonal``). Mini draws its corners, and so its layout, every game: 8 of the 12
ordered pairs are adjacent, 2 each diagonal."""


def layout_of_starts(starts: list[tuple[int, int]] | tuple[tuple[int, int], ...],
                     n: int) -> str:
    """The `START_LAYOUTS` name of two start cells on an ``n`` board (ValueError for other
    counts, or cells that are not corners)."""
    if len(starts) != 2:
        raise ValueError(f"a start layout is named for two agents, not {len(starts)}")
    (r0, c0), (r1, c1) = starts
    if any(p not in corners(n) for p in starts) or starts[0] == starts[1]:
        raise ValueError(f"{starts} are not two corners of a {n}x{n} board")
    if r0 == r1 or c0 == c1:
        return "adjacent"
    return "main-diagonal" if {starts[0], starts[1]} == {(1, 1), (n - 2, n - 2)} \
        else "anti-diagonal"


def draws_start_layouts(cfg: GameConfig) -> bool:
    """Whether games of ``cfg`` start in a layout drawn per game (two agents, corners drawn:
    mini), so that one can be chosen or stratified."""
    return cfg.num_agents == 2 and cfg.random_corners


def start_layout(state: State) -> str:
    """The start layout of a two-agent game's first state (`START_LAYOUTS`)."""
    n = state.config.board_size
    return layout_of_starts([divmod(a.position, n) for a in state.agents], n)


def _starts_of_layout(cfg: GameConfig, layout: str,
                      rng: np.random.Generator) -> list[tuple[int, int]]:
    """Two start corners in ``layout``, drawn uniformly among its ordered pairs."""
    if layout not in START_LAYOUTS:
        raise ValueError(f"unknown start layout {layout!r}; known: {', '.join(START_LAYOUTS)}")
    if cfg.num_agents != 2:
        raise ValueError(f"a start layout is chosen for two-agent games; {cfg.name} has "
                         f"{cfg.num_agents}")
    n = cfg.board_size
    if not cfg.random_corners:
        fixed = default_starts(cfg)
        if layout_of_starts(fixed, n) != layout:
            raise ValueError(f"{cfg.name} always starts {layout_of_starts(fixed, n)}, "
                             f"not {layout}")
        return fixed
    pairs = [[a, b] for a in corners(n) for b in corners(n)
             if a != b and layout_of_starts([a, b], n) == layout]
    return pairs[int(rng.integers(len(pairs)))]


def new_game(config: str | GameConfig, seed: int | np.random.Generator | None = None,
             layout: str | None = None) -> State:
    """A fresh game of ``config``: the same seed gives the same game. ``layout`` (two-agent
    games, `START_LAYOUTS`) chooses the start corners' layout; on a config that draws its
    corners (mini) they are then drawn within that layout, and the rest of the board as
    usual. Without it the draws are the reference's, unchanged."""
    cfg = get_config(config)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if layout is not None:
        starts = _starts_of_layout(cfg, layout, rng)
    elif cfg.random_corners:
        all_corners = corners(cfg.board_size)
        starts = [all_corners[k] for k in rng.permutation(4)[:cfg.num_agents].tolist()]
    else:
        starts = default_starts(cfg)
    lay = _layout(cfg, tuple(starts))
    board, wood = _lay_walls(lay, cfg.board_size, rng)
    return State(cfg, 0, board, lay.agents, (), (), make_items(cfg, wood, rng))
