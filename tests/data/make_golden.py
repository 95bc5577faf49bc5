"""Regenerate the golden replays in this folder: ``python tests/data/make_golden.py [DIR]``.

Each golden is one deterministic game (seeded agents, seeded or hand-built start) recorded
with `env.replays.replay.record_game`; `tests/test_golden.py` replays them all and checks every
per-step state digest, so any change to the rules shows up as the first step that differs.
Regenerate only when the rules change on purpose, and say so in the commit.

The set covers the four configs, wins, ties by time-out, suicides, power-ups, chain
explosions and kicks (the last two from hand-built positions played by `Kicker`, a
scripted player that walks into bombs it can kick).
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np
ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import env  # noqa: E402
from env.agents import Agent  # noqa: E402
from env.ascii import text_to_board  # noqa: E402
from env.constants import BOMB, EXTRA_BOMB, INCR_RANGE, KICK, LAY_BOMB, PASSAGE, STOP  # noqa: E402
from env.replays.replay import Replay, game_events, record_game, replay  # noqa: E402
from env.state import is_consistent  # noqa: E402

DATA = Path(__file__).resolve().parent
SIZE_LIMIT = 200_000
"""Bytes for all goldens together."""

_MOVES = {1: (-1, 0), 2: (1, 0), 3: (0, -1), 4: (0, 1)}
_WALKABLE = (PASSAGE, EXTRA_BOMB, INCR_RANGE, KICK)


class Kicker(Agent):
    """Seeks kicks: walks into an adjacent bomb when it can kick (80%), lays a bomb now and
    then, and otherwise steps at random onto open cells, preferring ones no bomb's blast
    line reaches (walls ignored), so that it lives long enough to kick again."""

    name = "kicker"

    def act(self, observation: dict[str, Any], state=None) -> int:
        board = observation["board"]
        n = board.shape[0]
        r, c = (int(v) for v in observation["position"])
        inside = {a: (r + dr, c + dc) for a, (dr, dc) in _MOVES.items()
                  if 0 <= r + dr < n and 0 <= c + dc < n}
        if observation["can_kick"]:
            kicks = [a for a, (rr, cc) in inside.items() if board[rr, cc] == BOMB]
            if kicks and self.rng.random() < 0.8:
                return int(self.rng.choice(kicks))
        if observation["ammo"] > 0 and self.rng.random() < 0.25:
            return LAY_BOMB
        strength = observation["bomb_blast_strength"]
        bombs = list(zip(*np.nonzero(strength)))

        def threatened(rr: int, cc: int) -> bool:
            return any((rr == br and abs(cc - bc) < strength[br, bc])
                       or (cc == bc and abs(rr - br) < strength[br, bc]) for br, bc in bombs)

        steps = {STOP: (r, c)}
        steps.update((a, cell) for a, cell in inside.items() if board[cell] in _WALKABLE)
        safe = [a for a, cell in steps.items() if not threatened(*cell)]
        return int(self.rng.choice(safe or list(steps)))


def _start(config: str, ascii_board: str, agents: list[tuple[int, int, int, bool]],
           bombs: list[tuple[int, int, int, int, int]], items: list[tuple[int, int]]) -> env.State:
    """A hand-built position. ``agents``: (ammo, blast, can_kick) per agent in id order,
    found on the board by their digit; ``bombs``: (cell, life, strength, direction, owner)
    with cell given as row*n+col; ``items``: (cell, code) hidden under wood."""
    board, n = text_to_board(ascii_board)
    cfg = env.get_config(config)
    assert n == cfg.board_size, (n, cfg.board_size)
    states = []
    for i, (ammo, blast, kick) in enumerate(agents):
        states.append(env.AgentState(i, board.index(bytes([10 + i])), True, ammo, blast, kick))
    state = env.State(cfg, 0, board, tuple(states), tuple(env.Bomb(*b) for b in bombs), (),
                      tuple(items))
    problems = is_consistent(state)
    assert not problems, problems
    return state


KICK_ARENA = """
0 . . . . . . .
. # . + . # . .
. . . . k . . .
. + . # # . + .
. . . # # . . .
. # e . . . # .
. . + . . r . .
. . . . . . . 1
"""

ROLLING_BOMBS = """
0 . . . . . . . . . 1
. . . . . . . . . . .
. . b b b . . + . . .
. . . . . . . + . . .
. . . . # . # . . . .
. b . . . . . . . b .
. . . . # . # . . . .
. . . + . . . . . . .
. . . e . r . k . . .
. . . . . . . . . . .
2 . . . . . . . . . 3
"""


def kick_arena(seed: int) -> Replay:
    n = 8
    start = _start("mini", KICK_ARENA, [(3, 2, True), (3, 2, True)], [],
                   [(1 * n + 3, INCR_RANGE), (3 * n + 1, EXTRA_BOMB), (3 * n + 6, KICK),
                    (6 * n + 2, EXTRA_BOMB)])
    return record_game("mini", [Kicker(seed * 2 + 1), Kicker(seed * 2 + 2)], seed,
                       initial_state=start)


def rolling_bombs(seed: int) -> Replay:
    n = 11
    # A chain fuse (lives 1, 4, 7 side by side), two bombs rolling at each other along row
    # 5, kick-capable players with spare ammo, and power-ups lying open.
    bombs = [(2 * n + 2, 1, 2, 0, 0), (2 * n + 3, 4, 2, 0, 0), (2 * n + 4, 7, 3, 0, 1),
             (5 * n + 1, 9, 2, 4, 2), (5 * n + 9, 9, 2, 3, 3)]
    start = _start("ffa", ROLLING_BOMBS, [(2, 3, True)] * 4, bombs,
                   [(2 * n + 7, KICK), (7 * n + 3, INCR_RANGE)])
    return record_game("ffa", [Kicker(seed * 4 + i + 1) for i in range(4)], seed,
                       initial_state=start)


def _most_eventful(make: Callable[[int], Replay], seeds: range, keys: tuple[str, ...]) -> Replay:
    """The first seed's game with the most of ``keys`` (deterministic, like the rest)."""
    best, best_score = None, -1
    for seed in seeds:
        rep = make(seed)
        events = game_events(list(replay(rep)))
        score = sum(events[k] for k in keys)
        if score > best_score:
            best, best_score = rep, score
    assert best is not None
    return best


class Scripted(Agent):
    """Plays the actions of one slot of a recorded game, in order."""

    name = "scripted"

    def __init__(self, actions: list[int]) -> None:
        super().__init__(0)
        self.actions = actions
        self.t = 0

    def act(self, observation: dict[str, Any], state=None) -> int:
        self.t += 1
        return self.actions[self.t - 1]


def _replayed(path: Path) -> Replay:
    """The game of replay ``path`` recorded again, each slot playing its recorded actions
    (same config, seed and start, so the same game)."""
    from env.replays.replay import load

    old = load(path)
    # A dead agent is not asked to act, so each slot's script holds its living steps only.
    states = list(replay(old))
    scripts = [[a[slot] for s, a in zip(states, old.actions) if s.agents[slot].alive]
               for slot in range(len(old.actions[0]))]
    return record_game(old.config, [Scripted(x) for x in scripts], old.metadata["seed"])


GOLDENS: dict[str, Callable[[], Replay]] = {
    "mini_random_static": lambda: record_game("mini", ["random", "static"], 0),
    "onevsone_rule_based_timeout": lambda: record_game("OneVsOne-v0",
                                                       ["rule-based", "rule-based"], 0),
    "ffa_random": lambda: record_game("ffa", ["random"] * 4, 1),
    "ffa_rule_based_vs_random": lambda: record_game(
        "ffa", ["rule-based", "random", "rule-based", "random"], 6),
    "team_rule_based": lambda: record_game("team", ["rule-based"] * 4, 1),
    # Rule-based against random, as recorded before the rule-based agent's random stream
    # changed (issue 19): its format-1 twin in v1/ must record the same game.
    "team_rule_based_vs_random": lambda: _replayed(DATA / "v1" /
                                                   "golden_team_rule_based_vs_random.json"),
    "mini_kick_arena": lambda: _most_eventful(kick_arena, range(30), ("kicks",)),
    "ffa_rolling_bombs": lambda: _most_eventful(rolling_bombs, range(30),
                                                ("kicks", "chain_explosions")),
}


def build_all() -> dict[str, Replay]:
    """Every golden replay, by name (the file is ``golden_<name>.json``)."""
    return {name: make() for name, make in GOLDENS.items()}


def main(out: Path = DATA) -> None:
    """Write every golden into ``out`` and print what each covers."""
    out.mkdir(parents=True, exist_ok=True)
    total = 0
    for name, rep in build_all().items():
        path = out / f"golden_{name}.json"
        rep.save(path)
        size = path.stat().st_size
        total += size
        events = game_events(list(replay(rep)))
        shown = ", ".join(f"{k} {v}" for k, v in events.items() if v)
        print(f"{path.name}: {rep.result['result']} after {rep.result['steps']} steps, "
              f"{size} bytes; {shown}")
    print(f"total {total} bytes")
    if total > SIZE_LIMIT:
        raise SystemExit(f"goldens take {total} bytes, over the {SIZE_LIMIT} limit")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else DATA)
