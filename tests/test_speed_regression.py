"""Regression pins for the simulator's speed work: optimising must not change the game.

* The rules pin plays seeded random games from fixed start states (built here, not by
  `env.new_game`, so that a change in board generation does not move it) and hashes every
  state JSON, reward, done flag and info along the way.
* The board-generation tests check what `env.board` promises for any seed: mirrored walls,
  breathing room, the reachability check, power-ups only under wood, determinism.

A deliberate rules change (a fixed bug) changes the pinned digests: re-print them with
``.venv/bin/python tests/test_speed_regression.py`` and say why in the commit.
"""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

import env
from env.ascii import text_to_board
from env.board import corners, inaccessible_passages
from env.constants import AGENT0, EXTRA_BOMB, INCR_RANGE, KICK, PASSAGE, RIGID, WOOD

GAMES = 300
# sha256 over every step of GAMES games per config; see the module docstring to re-print.
RULES_PINS = {
    "OneVsOne-v0": "0d70be3fa531506606db10735d25b0e8153fd082e83008a252dab16b66d565e3",
    "mini": "b8f6b951178b03e64580778026fc658660c6f1f22e9a015ef1da0f587f603d18",
    "ffa": "1ce2f5962bcde10cda1680cb920ea0770cc9f7146d38e8eb498910ea1140939e",
    "team": "47a4714c4030a006ff42999809e263e5b409b9dde2b0ead9220d1007b77906a5",
}


def pin_start(config: str, seed: int) -> env.State:
    """A start state drawn without `env.board`: mirrored random walls, power-ups under
    wood, agents at corners with free cells beside them, and varied abilities (kick, ammo,
    range) so that kicks, chains and pick-ups all happen in random play."""
    cfg = env.get_config(config)
    rng = np.random.default_rng(seed)
    n = cfg.board_size
    picks = rng.choice(4, size=cfg.num_agents, replace=False)
    starts = [corners(n)[int(k)] for k in picks]
    board = np.zeros((n, n), dtype=np.uint8)
    keep = set()
    for r, c in starts:
        keep.update({(r, c), (r, c + (1 if c == 1 else -1)), (r + (1 if r == 1 else -1), c)})
    keep |= {(c, r) for r, c in keep}
    pairs = [(r, c) for r in range(n) for c in range(r + 1, n) if (r, c) not in keep]
    order = rng.permutation(len(pairs))
    walls = int(rng.integers(len(pairs) // 3, 2 * len(pairs) // 3))
    for rank, k in enumerate(order[:walls]):
        r, c = pairs[int(k)]
        board[r, c] = board[c, r] = RIGID if rank % 3 == 0 else WOOD
    wood = [int(r) * n + int(c) for r, c in zip(*np.nonzero(board == WOOD))]
    hidden = rng.permutation(len(wood))[: min(len(wood), cfg.num_items)]
    items = tuple((wood[int(k)], (EXTRA_BOMB, INCR_RANGE, KICK)[int(rng.integers(3))])
                  for k in hidden)
    agents = []
    for i, (r, c) in enumerate(starts):
        board[r, c] = AGENT0 + i
        agents.append(env.AgentState(i, r * n + c, True, int(rng.integers(1, 4)),
                                     int(rng.integers(2, 5)), bool(rng.integers(2))))
    return env.State(cfg, 0, board.tobytes(), tuple(agents), (), (), items)


def play_digest(config: str, games: int, without_owners: bool = False) -> str:
    """sha256 over every state JSON, reward, done and info of ``games`` random games.
    ``without_owners`` hashes them as they were before flames had owners (no ``owners`` in
    the flames' JSON, no ``burned_by`` in info): `LEGACY_RULES_PINS` holds those digests."""
    h = hashlib.sha256()
    for game in range(games):
        s = pin_start(config, game)
        rng = np.random.default_rng(10_000 + game)
        # Half the games bomb rarely, so that they last and reach late-game positions.
        p_bomb = 1 / 6 if game % 2 else 1 / 40
        probs = [(1 - p_bomb) / 5] * 5 + [p_bomb]
        done = False
        while not done:
            acts = rng.choice(6, size=len(s.agents), p=probs).tolist()
            s, rewards, done, info = env.step(s, acts)
            d = env.state_to_dict(s)
            if without_owners:
                d["flames"] = [{"position": f["position"], "life": f["life"]}
                               for f in d["flames"]]
                info = {k: v for k, v in info.items() if k != "burned_by"}
            h.update(json.dumps([d, rewards, done, info], sort_keys=True).encode())
    return h.hexdigest()


@pytest.mark.parametrize("config", sorted(RULES_PINS))
def test_rules_unchanged_on_pinned_random_games(config):
    assert play_digest(config, GAMES) == RULES_PINS[config]


# The pins from before flames carried their owners (issue 8 item 3): the same games, hashed
# without what that change added, must still give them, so the change moved no rule.
LEGACY_RULES_PINS = {
    "OneVsOne-v0": "a4f148ca41e89a56e83d145688af892c24f8a33176b866c3cacb4ff87fb101cd",
    "mini": "351d8aa5f504f9e65259f05ee792a30d47b2217349bd1ebbdd10c33f8593573a",
    "ffa": "083b826cd03a5aef4cca6fa3895ee3e4a456adc9683e97fce956faed1aad13a5",
    "team": "5a5d4573fb88c2d5fabc1117312d3545dc43f11ddcfa3c3a642b6bed77de1e23",
}


@pytest.mark.parametrize("config", sorted(LEGACY_RULES_PINS))
def test_flame_owners_changed_no_rule(config):
    assert play_digest(config, GAMES, without_owners=True) == LEGACY_RULES_PINS[config]


# sha256 of the state JSON of `env.new_game(config, seed)` for seeds 0..99: which board a
# seed draws is not a rule (the spec leaves it free), but it must not drift by accident.
BOARD_PINS = {
    "OneVsOne-v0": "6bb2312e23e770f441777ed6280bc7dffa73cc1f55dc37c124d44942830cc741",
    "mini": "4ed05d538aa0e7fda08e2cb0d086a5298bba03863fdc64126bafbf704bc84114",
    "ffa": "29f309fa6be9a65fdc0ec221b788305bb34f294edd5d9ea76f060f65130282d8",
    "team": "1e2cd892ddceaabc6233e4abb0994c6281526ee0a14cff066a39218fe771996f",
}


def boards_digest(config: str, seeds: int = 100) -> str:
    h = hashlib.sha256()
    for seed in range(seeds):
        h.update(json.dumps(env.state_to_dict(env.new_game(config, seed)), sort_keys=True)
                 .encode())
    return h.hexdigest()


@pytest.mark.parametrize("config", sorted(BOARD_PINS))
def test_seeds_draw_the_pinned_boards(config):
    assert boards_digest(config) == BOARD_PINS[config]


# ----------------------------------------------------------------------------------------
# Board generation: what every seed's board must satisfy.

SEEDS = range(60)
CONFIGS = ("OneVsOne-v0", "mini", "ffa", "team")


def _grid(state: env.State) -> np.ndarray:
    n = state.config.board_size
    return np.frombuffer(state.board, dtype=np.uint8).reshape(n, n)


def _walls_only(grid: np.ndarray) -> np.ndarray:
    """Rigid/wood map (agents and items removed) to compare with its transpose."""
    return np.where((grid == RIGID) | (grid == WOOD), grid, PASSAGE)


@pytest.mark.parametrize("config", CONFIGS)
def test_boards_are_mirrored_with_the_configured_counts(config):
    cfg = env.get_config(config)
    for seed in SEEDS:
        grid = _grid(env.new_game(config, seed))
        walls = _walls_only(grid)
        assert (walls == walls.T).all(), seed
        assert int((grid == RIGID).sum()) == cfg.num_rigid, seed
        assert int((grid == WOOD).sum()) == cfg.num_wood, seed
        assert not np.diag(walls).any(), seed


@pytest.mark.parametrize("config", CONFIGS)
def test_agents_start_at_distinct_corners_with_breathing_room(config):
    cfg = env.get_config(config)
    n = cfg.board_size
    for seed in SEEDS:
        s = env.new_game(config, seed)
        grid = _grid(s)
        cells = [s.rc(a.position) for a in s.agents]
        assert len(set(cells)) == cfg.num_agents
        for a, (r, c) in zip(s.agents, cells):
            assert (r, c) in corners(n)
            assert grid[r, c] == AGENT0 + a.id
            assert (a.ammo, a.blast_strength, a.can_kick, a.alive) == (1, 2, False, True)
            dr, dc = (1 if r == 1 else -1), (1 if c == 1 else -1)
            room = [(r, c + dc), (r, c + 2 * dc), (r + dr, c), (r + 2 * dr, c)]
            for cell in room + [(y, x) for x, y in room]:
                assert grid[cell] not in (RIGID, WOOD), (seed, cell)
        if not cfg.random_corners:
            assert cells == ([(1, 1), (n - 2, n - 2)] if cfg.num_agents == 2 else corners(n))


@pytest.mark.parametrize("config", CONFIGS)
def test_at_most_four_passages_unreachable_from_the_last_agent(config):
    for seed in SEEDS:
        s = env.new_game(config, seed)
        assert inaccessible_passages(_grid(s), s.rc(s.agents[-1].position)) <= 4, seed


def test_inaccessible_passages_counts_a_walled_off_pocket():
    board, n = text_to_board("""
        0.#.
        ..#.
        ###.
        +...
    """)
    grid = np.frombuffer(board, dtype=np.uint8).reshape(n, n)
    # From the top-left the rigid walls cut off the right column and the bottom row (6
    # passages); from the bottom-right the top-left pocket (3), through wood which does not
    # block the fill.
    assert inaccessible_passages(grid, (0, 0)) == 6
    assert inaccessible_passages(grid, (3, 3)) == 3


@pytest.mark.parametrize("config", CONFIGS)
def test_items_hide_only_under_distinct_wood(config):
    cfg = env.get_config(config)
    for seed in SEEDS:
        s = env.new_game(config, seed)
        cells = [cell for cell, _ in s.items]
        assert len(cells) == len(set(cells)) == cfg.num_items
        assert all(s.board[cell] == WOOD for cell in cells)
        assert {code for _, code in s.items} <= {EXTRA_BOMB, INCR_RANGE, KICK}


def test_wood_lanes_in_four_player_games():
    n = 11
    for seed in range(10):
        grid = _grid(env.new_game("ffa", seed))
        for i in range(4, n - 4):
            for cell in ((1, i), (n - i - 1, 1), (n - 2, n - i - 1), (n - i - 1, n - 2)):
                assert grid[cell] == WOOD


@pytest.mark.parametrize("config", CONFIGS)
def test_a_seed_always_draws_the_same_game(config):
    for seed in range(10):
        assert env.new_game(config, seed) == env.new_game(config, seed)
    gen_a, gen_b = np.random.default_rng(5), np.random.default_rng(5)
    assert [env.new_game(config, gen_a) for _ in range(5)] == \
        [env.new_game(config, gen_b) for _ in range(5)]
    assert len({env.new_game(config, seed).board for seed in range(20)}) > 15


def test_mini_draws_every_corner_pairing():
    pairs = {tuple(a.position for a in env.new_game("mini", seed).agents) for seed in range(200)}
    assert len(pairs) == 12  # ordered pairs of distinct corners


if __name__ == "__main__":
    print("RULES_PINS")
    for name in sorted(RULES_PINS):
        print(f"    {name!r}: {play_digest(name, GAMES)!r},")
    print("BOARD_PINS")
    for name in sorted(BOARD_PINS):
        print(f"    {name!r}: {boards_digest(name)!r},")
