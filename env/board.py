"""Board generation from a seeded ``numpy.random.Generator`` (the reference's procedure:
mirrored walls, breathing room at the corners, wood lanes in 4-player games, the
reachability check, power-ups only under wood)."""
from __future__ import annotations

import numpy as np

from .config import GameConfig, get_config
from .constants import AGENT0, DEFAULT_BLAST_STRENGTH, EXTRA_BOMB, INCR_RANGE, KICK, PASSAGE, \
    RIGID, WOOD
from .state import AgentState, State

MAX_INACCESSIBLE_PASSAGES = 4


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


def _lay_board(cfg: GameConfig, rng: np.random.Generator,
               starts: list[tuple[int, int]]) -> np.ndarray:
    n = cfg.board_size
    board = np.zeros((n, n), dtype=np.uint8)
    free = {(r, c) for r in range(n) for c in range(n) if r != c}
    # Walls come in mirror pairs about the main diagonal, so every cell kept free is kept
    # free together with its mirror (this only matters for mini's off-diagonal corners).
    keep = set()
    for i, start in enumerate(starts):
        board[start] = AGENT0 + i
        keep.add(start)
        keep.update(_breathing_room(n, start))
    keep |= {(c, r) for r, c in keep}
    free -= keep
    num_wood = cfg.num_wood
    if cfg.num_agents == 4:
        for i in range(4, n - 4):
            for cell in ((1, i), (n - i - 1, 1), (n - 2, n - i - 1), (n - i - 1, n - 2)):
                board[cell] = WOOD
                free.discard(cell)
                num_wood -= 1
    # Sorted so that a seed picks the same cells on every Python (sets have no stable order).
    pool = sorted(free)
    for value, count in ((RIGID, cfg.num_rigid), (WOOD, num_wood)):
        while count > 0:
            r, c = pool[int(rng.integers(len(pool)))]
            board[r, c] = value
            board[c, r] = value
            pool.remove((r, c))
            pool.remove((c, r))
            count -= 2
    return board


def inaccessible_passages(board: np.ndarray, start: tuple[int, int]) -> int:
    """Passages that a flood fill through non-rigid cells from ``start`` cannot reach."""
    n = board.shape[0]
    seen = {start}
    stack = [start]
    while stack:
        r, c = stack.pop()
        for nr, nc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if 0 <= nr < n and 0 <= nc < n and (nr, nc) not in seen and board[nr, nc] != RIGID:
                seen.add((nr, nc))
                stack.append((nr, nc))
    passages = zip(*np.nonzero(board == PASSAGE))
    return sum(1 for p in passages if (int(p[0]), int(p[1])) not in seen)


def make_board(cfg: GameConfig, rng: np.random.Generator,
               starts: list[tuple[int, int]]) -> np.ndarray:
    """Lay walls until at most 4 passages are unreachable from the last agent's start."""
    while True:
        board = _lay_board(cfg, rng, starts)
        if inaccessible_passages(board, starts[-1]) <= MAX_INACCESSIBLE_PASSAGES:
            return board


def make_items(cfg: GameConfig, board: np.ndarray,
               rng: np.random.Generator) -> list[tuple[tuple[int, int], int]]:
    """Hide power-ups under distinct wood cells, each type uniform among the three."""
    wood = [(int(r), int(c)) for r, c in zip(*np.nonzero(board == WOOD))]
    count = min(cfg.num_items, len(wood))
    picks = rng.choice(len(wood), size=count, replace=False)
    kinds = rng.integers(0, 3, size=count)
    codes = (EXTRA_BOMB, INCR_RANGE, KICK)
    return [(wood[int(p)], codes[int(k)]) for p, k in zip(picks, kinds)]


def new_game(config: str | GameConfig, seed: int | np.random.Generator | None = None) -> State:
    """A fresh game of ``config``: the same seed gives the same game."""
    cfg = get_config(config)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    n = cfg.board_size
    if cfg.random_corners:
        picks = rng.choice(4, size=cfg.num_agents, replace=False)
        starts = [corners(n)[int(k)] for k in picks]
    else:
        starts = default_starts(cfg)
    board = make_board(cfg, rng, starts)
    items = make_items(cfg, board, rng)
    agents = tuple(AgentState(i, r * n + c, True, 1, DEFAULT_BLAST_STRENGTH, False)
                   for i, (r, c) in enumerate(starts))
    return State(cfg, 0, board.tobytes(), agents, (), (),
                 tuple((r * n + c, code) for (r, c), code in items))
