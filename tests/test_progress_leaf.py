"""The progress value at the depth limit (`planner_service.progress`,
`MCTSConfig.leaf_progress`): path costs on drawn boards, the value's bounds and its credit
for a kill that does not end the game, both engines valuing a leaf alike, the search
choosing a move towards the enemy where every outcome is out of reach, and the option
travelling through agent specs, the planner service's settings and `TrainConfig`."""
from __future__ import annotations

import random

import numpy as np
import pytest

from env import get_config, new_game, step
from env.compiled.kernel import layout, pack
from planner_service.agent import parse_spec
from planner_service.jit_search import _leaf_progress, _rollout_start
from planner_service.mcts import search
from planner_service.progress import (UNREACHABLE, WOOD_COST, enemies_of, progress_of,
                                      progress_value, root_costs, state_progress)
from planner_service.settings import MCTSConfig
from planner_service.wire import SETTING_TYPES
from env.constants import GameType
from tests.boards import make_state, small_config
from workers.config import TrainConfig


def _nearest(state, me: int = 0) -> int:
    """Our cheapest path cost to the nearest living enemy (the least of `root_costs`)."""
    dist = np.zeros(state.config.board_size ** 2, dtype=np.int64)
    return int(root_costs(state, me, enemies_of(state, me), dist)[1].min())


def _cost(picture: str, me: int = 0) -> int:
    return _nearest(make_state(picture), me)


def test_a_path_through_wood_costs_more_and_rigid_walls_close_it():
    assert _cost("""
        0 . . 1
        . . . .
        . . . .
        . . . .
    """) == 3
    # The straight way runs through one box; round it is 3 + 2 detour steps, the same.
    assert _cost("""
        0 + 1 .
        . # . .
        . . . .
        . . . .
    """) == min(1 + WOOD_COST, 5)
    # Walled in by rigid cells: no enemy in reach.
    assert _cost("""
        0 # . 1
        # . . .
        . . . .
        . . . .
    """) == UNREACHABLE
    # Wood is a way through, at its price.
    assert _cost("""
        0 + . 1
        + # . .
        . . . .
        . . . .
    """) == WOOD_COST + 2


def test_the_nearest_living_enemy_counts_and_teammates_do_not():
    state = make_state("""
        0 . . . 1
        . . . . .
        2 . . . .
        . . . . .
        . . . . 3
    """, config=small_config(5, 4, GameType.Team))
    # Team games: 0 and 2 play against 1 and 3.
    assert list(enemies_of(state, 0)) == [1, 3]
    assert _nearest(state) == 4


def test_the_value_is_the_progress_in_board_lengths_cut_to_the_weight():
    assert progress_value(14, 10, 8, 0.5) == pytest.approx(0.5 * 4 / 16)
    assert progress_value(10, 14, 8, 0.5) == pytest.approx(-0.5 * 4 / 16)
    assert progress_value(UNREACHABLE, 3, 8, 0.5) == 0.0
    assert progress_value(3, UNREACHABLE, 8, 0.5) == 0.0
    # Through progress_of: cut to the weight (a root cost no 8 x 8 board could give).
    board, nb = np.zeros(64, dtype=np.uint8), layout(get_config("mini")).neighbors
    one = np.ones(1, dtype=np.int64)
    scratch = np.zeros(1, dtype=np.int64), np.zeros(64, dtype=np.int64)
    far = progress_of(board, nb, 8, 0, np.array([1], np.int64), one, one,
                      np.array([60], np.int64), 0.5, *scratch)
    away = progress_of(board, nb, 8, 0, np.array([63], np.int64), one, one,
                       np.array([1], np.int64), 0.5, *scratch)
    assert far == 0.5 and away == pytest.approx(-0.5 * 13 / 16)


def _ffa_leaf(picture: str, dead_at_end: set[int]) -> float:
    """The Python engine's value, for agent 0, of a rollout that began at a drawn ffa root
    and ended on the same board with ``dead_at_end`` killed."""
    root = make_state(picture, config=small_config(6, 3))
    end = root.replace(agents=[a._replace(alive=False) if a.id in dead_at_end else a
                               for a in root.agents])
    dist = np.zeros(36, dtype=np.int64)
    enemies = enemies_of(root, 0)
    return state_progress(end, root, 0, enemies, root_costs(root, 0, enemies, dist), 0.5,
                          dist)


def test_a_kill_that_does_not_end_the_game_counts_as_progress_not_as_a_step_back():
    picture = """
        0 . 1 . . .
        . . . . . .
        . . . . . .
        . . . . . .
        . . . . . .
        . . . . . 2
    """
    assert _ffa_leaf(picture, set()) == 0.0  # nothing moved, nothing died
    # The nearest enemy died: the far one left is no step back, and the kill is worth
    # the weight (the cost to enemy 2 is the same at the root and at the leaf).
    assert _ffa_leaf(picture, {1}) == 0.5
    assert _ffa_leaf(picture, {2}) == 0.5


def test_both_engines_value_a_leaf_alike():
    """The compiled search's `_rollout_start` and `_leaf_progress` on packed states and the
    Python engine's `_Search._progress` on `State`s: equal on rollouts of real games (a
    rollout's start positions over its end's board), enemies dead at either end included."""
    from planner_service.mcts import _Search

    rng = random.Random(3)
    checked = kills = 0
    for seed in range(20):
        state = new_game("mini" if seed % 2 else "ffa", seed)
        lay = layout(state.config)
        n = state.config.board_size
        dist = np.zeros(n * n, dtype=np.int64)
        history = [state]
        for t in range(120):
            result = step(state, [rng.randrange(6) for _ in state.agents])
            if result.done:
                break
            state = result.state
            history.append(state)
        for t in range(0, len(history) - 10, 7):
            start, end = history[t], history[t + 10]
            for me in range(start.config.num_agents):
                if not start.agents[me].alive:
                    continue  # the search ended the simulation with our agent's death
                search = _Search(history[0], me, MCTSConfig(leaf_progress=0.5),
                                 random.Random(0), None)
                expected = search._progress(end, start)
                enemies = enemies_of(history[0], me)
                root_alive, costs = root_costs(history[0], me, enemies, dist)
                start_cells, alive_end, targets = (np.zeros(len(enemies), np.int64)
                                                   for _ in range(3))
                cell = _rollout_start(lay.cfg, pack(start), me, enemies, start_cells)
                got = _leaf_progress(lay.cfg, lay.neighbors, pack(end), cell, enemies,
                                     start_cells, alive_end, root_alive, costs, 0.5,
                                     targets, dist)
                assert got == pytest.approx(expected), (seed, t, me)
                checked += 1
                kills += any(not end.agents[e].alive for e in enemies)
    assert checked > 50 and kills > 0


@pytest.mark.parametrize("engine", ["jit", "python"])
def test_where_no_outcome_is_in_reach_the_search_moves_towards_the_enemy(engine):
    # A main-diagonal start: the enemy lies beyond any 10-step rollout, through wood.
    state = new_game("mini", 701)
    me = 0
    before = _nearest(state, me)
    plain = search(state, me, MCTSConfig(rollouts=75, rollout_policy="safe", engine=engine),
                   random.Random(0))
    assert set(plain.q_values) == {0.0}  # every leaf undecided: nothing tells them apart
    config = MCTSConfig(rollouts=75, rollout_policy="safe", leaf_progress=0.5, c=0.3,
                        engine=engine)
    nearer = 0
    for seed in range(5):
        result = search(state, me, config, random.Random(seed))
        after = step(state, [result.action if i == me else 0 for i in range(2)]).state
        nearer += _nearest(after, me) < before
        assert max(result.q_values) > 0
    assert nearer >= 4


def test_a_progress_search_beats_static_without_dying():
    from env.play import run_games

    stats = run_games("mini", ["mcts:75:safe:progress0.5:c0.3", "static"], games=4, seed=0)
    me = stats.slots[0]
    assert me.wins >= 3 and me.suicides == 0, stats.summary()


def test_the_option_travels_in_agent_specs_settings_and_the_train_config():
    assert parse_spec("75:safe:progress0.5").leaf_progress == 0.5
    assert parse_spec("75").leaf_progress == 0.0
    assert "leaf_progress" in SETTING_TYPES
    from planner_service.wire import WireError, _config

    assert _config(MCTSConfig(), {"leaf_progress": 0.5}).leaf_progress == 0.5
    for bad in (True, 2.0, "0.5"):
        with pytest.raises(WireError):
            _config(MCTSConfig(), {"leaf_progress": bad})
    with pytest.raises(ValueError, match="leaf_progress"):
        MCTSConfig(leaf_progress=2.0)
    with pytest.raises(ValueError, match="leaf_progress"):
        MCTSConfig(leaf_progress=0.5, leaf_value=True)
    with pytest.raises(ValueError, match="leaf_progress"):
        TrainConfig(leaf_progress=-0.1)
    with pytest.raises(ValueError, match="progressx"):
        parse_spec("75:progressx")
    assert TrainConfig(leaf_progress=0.5).leaf_progress == 0.5


def test_the_demonstrators_search_takes_the_ucb_constant_and_the_progress_weight():
    from workers.actors import PlannerActor

    config = TrainConfig(ucb_c=0.3, leaf_progress=0.5, rollout_policy="safe")
    actor = PlannerActor(config, [], None, np.random.SeedSequence(0),
                         np.random.default_rng(0), heartbeat=lambda: None, log=lambda _: None)
    assert actor.settings.c == 0.3 and actor.settings.leaf_progress == 0.5
    assert actor.settings.rollout_policy == "safe"
    assert TrainConfig().ucb_c == pytest.approx(2 ** 0.5)
    with pytest.raises(ValueError, match="ucb_c"):
        TrainConfig(ucb_c=-1.0)


def test_a_training_config_is_refused_for_any_search_setting_the_planner_refuses():
    # One set of rules for a search: TrainConfig builds its demonstrators' MCTSConfig, and
    # the message names the training option (ucb_c), not the search's own field (c).
    from workers.config import planner_settings

    with pytest.raises(ValueError, match="^ucb_c must be a finite number >= 0"):
        TrainConfig(ucb_c=-0.5)
    with pytest.raises(ValueError, match="leaf_progress and leaf_value"):
        TrainConfig(leaf_progress=0.5, leaf_value=True)
    with pytest.raises(ValueError, match="^leaf_progress must be a number in"):
        TrainConfig(leaf_progress=1.5)
    settings = planner_settings(TrainConfig(rollouts=75, hot_rollouts=150, ucb_c=0.3,
                                            imitation_gate="halves", leaf_progress=0.5), seed=7)
    assert (settings.rollouts, settings.hot_rollouts, settings.c) == (37, 75, 0.3)
    assert (settings.leaf_progress, settings.seed) == (0.5, 7)
    assert planner_settings(TrainConfig(rollouts=75)).rollouts == 75
