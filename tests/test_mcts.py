"""The UCT planner: UCB arithmetic, escapes from certain death, the corridor, determinism."""
from __future__ import annotations

import math

import numpy as np
import pytest

import env
from env.ascii import text_to_board
from env.config import get_config
from env.constants import DOWN, LAY_BOMB, LEFT, RIGHT, STOP, UP
from env.state import AgentState, Bomb, State
from dataclasses import replace

from planner_service.mcts import (MCTSConfig, Node, SearchResult, distinct_actions, is_hot,
                                  search, select_child, ucb)


def make_state(text: str, agents: list[tuple[int, int, int]], bombs=(), ammo=0) -> State:
    """A `mini` state from ASCII art; ``agents`` are (row, col, blast) and drawn on the board
    from the list, ``bombs`` are (row, col, life, strength, owner)."""
    board, n = text_to_board(text)
    board = bytearray(board)
    cells = []
    for i, (r, c, _) in enumerate(agents):
        board[r * n + c] = 10 + i
        cells.append(r * n + c)
    states = tuple(AgentState(i, cells[i], True, ammo, blast, False)
                   for i, (_, _, blast) in enumerate(agents))
    bomb_list = tuple(Bomb(r * n + c, life, strength, 0, owner)
                      for r, c, life, strength, owner in bombs)
    for b in bomb_list:
        if board[b.position] < 10:
            board[b.position] = 3
    return State(get_config("mini"), 10, bytes(board), states, bomb_list)


# -- UCB arithmetic on hand-built trees ------------------------------------------------------


def hand_tree(stats: dict[int, tuple[int, float]]) -> Node:
    root = Node()
    for action, (visits, value) in stats.items():
        child = Node()
        child.visits, child.value = visits, value
        root.children[action] = child
    root.visits = sum(v for v, _ in stats.values())
    return root


def test_ucb_formula_matches_hand_values():
    assert ucb(0.5, math.log(10), 4, math.sqrt(2)) == pytest.approx(0.5 + math.sqrt(2) * math.sqrt(math.log(10) / 4))
    assert ucb(-1.0, math.log(100), 1, 1.0) == pytest.approx(-1.0 + math.sqrt(math.log(100)))
    assert ucb(0.3, math.log(5), 0, 1.0) == math.inf


def test_select_child_picks_the_largest_ucb():
    # n(s) = 20. Child 0: Q = 0.5, n = 10 -> 0.5 + sqrt(2 ln20 / 10) = 1.2741
    # child 1: Q = 0.2, n = 4 -> 0.2 + sqrt(2 ln20 / 4) = 1.4240; child 4: Q = 0.9, n = 6 -> 1.8971
    root = hand_tree({0: (10, 5.0), 1: (4, 0.8), 4: (6, 5.4)})
    assert select_child(root, [0, 1, 4], math.sqrt(2)) == 4
    # With no exploration the best mean wins; with a large C the least visited does.
    assert select_child(root, [0, 1], 0.0) == 0
    assert select_child(root, [0, 1, 4], 10.0) == 1


def test_select_child_prefers_an_unvisited_child_and_respects_the_allowed_set():
    root = hand_tree({0: (10, 9.0), 2: (5, 1.0)})
    assert select_child(root, [0, 2, 3], math.sqrt(2)) == 3  # child 3 does not exist yet
    assert select_child(root, [2], math.sqrt(2)) == 2


def test_distinct_actions_drop_moves_into_walls_and_bombs_without_ammo():
    s = make_state("""
        ########
        #0.+...#
        #.#....#
        ########
        ########
        ########
        ######1#
        ########""", [(1, 1, 2), (6, 6, 2)], ammo=1)
    assert distinct_actions(s, 0) == [STOP, DOWN, RIGHT, LAY_BOMB]
    assert distinct_actions(s, 1) == [STOP, LAY_BOMB]
    on_bomb = make_state("""
        ########
        #0.+...#
        #.#....#
        ########
        ########
        ########
        ######1#
        ########""", [(1, 1, 2), (6, 6, 2)], bombs=[(1, 1, 5, 2, 0)], ammo=1)
    assert LAY_BOMB not in distinct_actions(on_bomb, 0)


# -- planning --------------------------------------------------------------------------------

# Agent 0 at (1,2), next to a bomb at (1,1) that explodes this step and reaches 2 cells: left
# walks into the bomb and bounces back, right stays in the blast, stop stays; only Down lives.
ESCAPE = """
    ########
    #b0..+.#
    ##.##..#
    ##.....#
    ########
    #......#
    #.....1#
    ########"""


@pytest.fixture(params=["jit", "python"])
def engine(request):
    """Both searches: the compiled one (the default for random rollouts) and the Python one."""
    return request.param


def test_escapes_a_certain_death_in_one_move(engine):
    s = make_state(ESCAPE, [(1, 2, 2), (6, 6, 2)], bombs=[(1, 1, 1, 3, 1)])
    for action in (STOP, LEFT, RIGHT, UP):
        assert not env.step(s, [action, STOP]).state.agents[0].alive
    assert env.step(s, [DOWN, STOP]).state.agents[0].alive
    chosen = [search(s, 0, MCTSConfig(engine=engine, rollouts=75), seed).action for seed in range(20)]
    assert chosen.count(DOWN) >= 19, chosen


# The agent stands on its own bomb (life 3, reach 3) at the end of a corridor: only
# Right, Right, Down reaches the pocket out of the blast before it explodes.
CORRIDOR = """
    ########
    #0...+.#
    ###.####
    ###.####
    ########
    #......#
    #.....1#
    ########"""


def test_corridor_is_solved(engine):
    start = make_state(CORRIDOR, [(1, 1, 4), (6, 6, 2)], bombs=[(1, 1, 3, 4, 0)])
    for seed in range(5):
        s = start
        actions = []
        for move in range(4):
            result = search(s, 0, MCTSConfig(engine=engine, rollouts=75), seed * 10 + move)
            actions.append(result.action)
            s = env.step(s, [result.action, STOP]).state
            assert s.agents[0].alive, (seed, actions)
        assert s.agents[0].position // 8 >= 2, (seed, actions)  # in the pocket
        assert actions[:3] == [RIGHT, RIGHT, DOWN], (seed, actions)


# Agent 0 in the top-left room, agent 1 far away in the other corner.
QUIET = """
    ########
    #0.....#
    #......#
    #......#
    #......#
    #......#
    #.....1#
    ########"""


def test_hot_rollouts_apply_near_bombs_flames_and_opponents_only(engine):
    # The paper's footnote: more rollouts near bombs or opponents. A state is hot when a
    # bomb, a flame or a living opponent is within hot_radius cells (Manhattan); there the
    # search runs hot_rollouts simulations, elsewhere rollouts.
    far = make_state(QUIET, [(1, 1, 2), (6, 6, 2)])
    bomb_near = make_state(QUIET, [(1, 1, 2), (6, 6, 2)], bombs=[(1, 3, 5, 2, 1)])
    bomb_far = make_state(QUIET, [(1, 1, 2), (6, 6, 2)], bombs=[(5, 5, 5, 2, 1)])
    opponent_near = make_state(QUIET, [(1, 1, 2), (3, 2, 2)])
    assert not is_hot(far, 0, 3) and not is_hot(bomb_far, 0, 3)
    assert is_hot(bomb_near, 0, 3) and is_hot(opponent_near, 0, 3)
    assert not is_hot(opponent_near, 0, 2)  # 3 cells away: outside a radius of 2
    flames = env.step(make_state(QUIET, [(1, 1, 2), (6, 6, 2)], bombs=[(1, 4, 1, 2, 1)]),
                      [STOP, STOP]).state
    assert flames.flames and not flames.bombs and is_hot(flames, 0, 3)
    cfg = MCTSConfig(engine=engine, rollouts=10, hot_rollouts=40, depth=4)
    for state, want in ((far, 10), (bomb_far, 10), (bomb_near, 40), (opponent_near, 40),
                        (flames, 40)):
        assert search(state, 0, cfg, 0).simulations == want
    # The same search as a plain one with that many rollouts, seed for seed.
    plain = search(bomb_near, 0, MCTSConfig(engine=engine, rollouts=40, depth=4), 0)
    hot = search(bomb_near, 0, cfg, 0)
    assert (hot.action, hot.visits, hot.q_values) == (plain.action, plain.visits, plain.q_values)
    with pytest.raises(ValueError, match="hot_rollouts"):
        MCTSConfig(hot_rollouts=0)
    from planner_service.agent import parse_spec
    assert parse_spec("50:hot150:r2") == MCTSConfig(rollouts=50, hot_rollouts=150, hot_radius=2)


def test_search_is_deterministic_for_a_seed(engine):
    s = env.new_game("mini", seed=4)
    cfg = MCTSConfig(engine=engine, rollouts=40, depth=8)
    a = search(s, 0, cfg, 123)
    b = search(s, 0, cfg, 123)
    assert (a.action, a.visits, a.q_values, a.simulated_steps) == \
           (b.action, b.visits, b.q_values, b.simulated_steps)
    c = search(s, 0, cfg, np.random.default_rng(123))
    d = search(s, 0, cfg, np.random.default_rng(123))
    assert (c.visits, c.q_values) == (d.visits, d.q_values)
    seeded = search(s, 0, MCTSConfig(engine=engine, rollouts=40, depth=8, seed=7))
    assert seeded.visits == search(s, 0, MCTSConfig(engine=engine, rollouts=40, depth=8, seed=7)).visits


def test_result_fields_are_consistent(engine):
    s = env.new_game("mini", seed=2)
    r = search(s, 1, MCTSConfig(engine=engine, rollouts=30, depth=5), 0)
    assert sum(r.visits) == r.simulations == 30
    assert r.visits[r.action] == max(r.visits)
    assert all(-1.0 <= q <= 1.0 for q in r.q_values)
    assert 30 <= r.simulated_steps <= 30 * (5 + 30)  # a rollout of 5 below a path of at most 30
    for a in range(6):
        if a not in distinct_actions(s, 1):
            assert r.visits[a] == 0
    assert SearchResult.from_dict(r.to_dict()) == r


def test_search_does_not_mutate_its_input(engine):
    s = env.new_game("mini", seed=5)
    before = env.state_to_dict(s)
    search(s, 0, MCTSConfig(engine=engine, rollouts=20), 1)
    assert env.state_to_dict(s) == before


def test_time_budget_and_stop_at(engine):
    import time

    s = env.new_game("mini", seed=6)
    r = search(s, 0, MCTSConfig(engine=engine, budget_ms=30.0), 0)
    assert r.simulations >= 1 and r.elapsed_s < 0.5 and not r.truncated
    cut = search(s, 0, MCTSConfig(engine=engine, rollouts=100000), 0, stop_at=time.perf_counter() + 0.02)
    assert cut.truncated and 1 <= cut.simulations < 100000


def test_dead_agent_gets_stop_and_bad_settings_are_refused():
    s = make_state(ESCAPE, [(1, 2, 2), (6, 6, 2)], bombs=[(1, 1, 1, 3, 1)])
    dead = env.step(s, [STOP, STOP]).state
    assert search(dead, 0, MCTSConfig(rollouts=5), 0).action == STOP
    for bad in ({"rollouts": 0}, {"depth": -1}, {"rollout_policy": "greedy"},
                {"discount": 0.0}, {"budget_ms": -5.0}, {"c": float("nan")}):
        with pytest.raises(ValueError):
            MCTSConfig(**bad)
    with pytest.raises(ValueError, match="policy_fn"):
        search(s, 0, MCTSConfig(rollout_policy="policy"), 0)
    with pytest.raises(ValueError, match="agent_id"):
        search(s, 2, MCTSConfig(), 0)
    with pytest.raises(ValueError, match="engine"):
        MCTSConfig(engine="gpu")
    assert MCTSConfig().compiled and MCTSConfig(rollout_policy="policy").compiled
    assert MCTSConfig(engine="jit", rollout_policy="policy").compiled
    assert not MCTSConfig(rollout_policy="policy", leaf_value=True).compiled
    assert MCTSConfig(rollout_policy="rule-based").compiled
    assert MCTSConfig(rollout_policy="safe").compiled
    assert not MCTSConfig(rollout_policy="safe", engine="python").compiled


BOARD_POLICIES = ("random", "rule-based", "safe")


@pytest.mark.parametrize("policy", BOARD_POLICIES)
def test_every_rollout_policy_escapes_and_solves_the_corridor(engine, policy):
    s = make_state(ESCAPE, [(1, 2, 2), (6, 6, 2)], bombs=[(1, 1, 1, 3, 1)])
    cfg = MCTSConfig(engine=engine, rollouts=60, rollout_policy=policy)
    assert [search(s, 0, cfg, seed).action for seed in range(3)] == [DOWN] * 3
    s = make_state(CORRIDOR, [(1, 1, 4), (6, 6, 2)], bombs=[(1, 1, 3, 4, 0)])
    actions = []
    for move in range(3):
        actions.append(search(s, 0, replace(cfg, rollouts=75), move).action)
        s = env.step(s, [actions[-1], STOP]).state
        assert s.agents[0].alive, actions
    assert actions == [RIGHT, RIGHT, DOWN]


@pytest.mark.parametrize("policy", ["rule-based", "safe"])
def test_board_reading_rollouts_see_what_random_ones_miss(engine, policy):
    # After Down, random rollouts win often (the random opponent blows itself up: Q > 0);
    # rule-based and safe opponents do not, and our agent's own rollouts do not die either,
    # so Q(Down) is set by the tree's own blunders alone: the same under both policies, both
    # engines and every seed (the rollouts never end the game within the depth).
    s = make_state(ESCAPE, [(1, 2, 2), (6, 6, 2)], bombs=[(1, 1, 1, 3, 1)])
    random_q = [search(s, 0, MCTSConfig(engine=engine, rollouts=100), k).q_values[DOWN]
                for k in range(3)]
    qs = [search(s, 0, MCTSConfig(engine=engine, rollouts=100, rollout_policy=policy),
                 k).q_values[DOWN] for k in range(3)]
    assert min(random_q) > 0 > max(qs)
    assert max(qs) - min(qs) < 1e-12


def test_agent_specs_name_the_rollout_policies():
    from env.agents import make_agent
    from env.observe import observe
    from planner_service.agent import parse_spec

    for policy in BOARD_POLICIES:
        assert parse_spec(f"75:{policy}") == MCTSConfig(rollouts=75, rollout_policy=policy)
    s = make_state(ESCAPE, [(1, 2, 2), (6, 6, 2)], bombs=[(1, 1, 1, 3, 1)])
    for spec in ("mcts:75:rule-based", "mcts:75:safe", "mcts:20:safe:python"):
        agent = make_agent(spec, seed=1)
        agent.init_agent(0, s.config)
        assert agent.act(observe(s, 0), state=s) == DOWN


@pytest.mark.parametrize("policy", ["rule-based", "safe"])
def test_both_engines_agree_with_board_reading_rollouts(policy):
    s = env.new_game("team", seed=4)
    for _ in range(8):
        s = env.step(s, [LAY_BOMB if s.step_count == 3 else DOWN, STOP, UP, STOP]).state
    runs = {e: [search(s, 0, MCTSConfig(rollouts=60, depth=8, engine=e,
                                        rollout_policy=policy), k) for k in range(2)]
            for e in ("jit", "python")}
    for a in distinct_actions(s, 0):
        q = {e: np.mean([r.q_values[a] for r in rs]) for e, rs in runs.items()}
        assert abs(q["jit"] - q["python"]) < 0.15, (a, q)


def test_both_engines_agree_on_the_value_of_the_root_actions():
    # Same algorithm, different random streams: with many simulations each engine's root Q
    # values estimate the same expectations, so they must be close on a mid-game state.
    s = env.new_game("mini", seed=9)
    for _ in range(6):
        s = env.step(s, [LAY_BOMB if s.step_count == 2 else RIGHT, STOP]).state
    runs = {e: [search(s, 0, MCTSConfig(rollouts=300, depth=10, engine=e), k) for k in range(4)]
            for e in ("jit", "python")}
    for a in distinct_actions(s, 0):
        q = {e: np.mean([r.q_values[a] for r in rs]) for e, rs in runs.items()}
        assert abs(q["jit"] - q["python"]) < 0.1, (a, q)


def test_policy_rollouts_follow_the_policy_and_batch_calls():
    pytest.importorskip("env.features")
    s = env.new_game("mini", seed=8)
    calls = []

    def always_stop(features):
        calls.append(features.shape)
        assert features.dtype == np.float32 and features.shape[1:] == (28, 8, 8)
        probs = np.zeros((len(features), 6), np.float32)
        probs[:, STOP] = 1.0
        return probs

    cfg = MCTSConfig(rollouts=32, depth=6, rollout_policy="policy", policy_batch=8)
    r = search(s, 0, cfg, 0, policy_fn=always_stop)
    assert r.simulations == 32
    assert max(shape[0] for shape in calls) > 1  # batched
    assert len(calls) <= 4 * 6  # at most one call per wave and rollout step


def test_policy_rollouts_use_the_policy_even_one_at_a_time():
    pytest.importorskip("env.features")
    s = env.new_game("mini", seed=9)
    seen = []

    def uniform(features):
        seen.append(len(features))
        return np.full((len(features), 6), 1 / 6, np.float32)

    search(s, 0, MCTSConfig(rollouts=10, depth=4, rollout_policy="policy", policy_batch=1), 0,
           policy_fn=uniform)
    assert seen and max(seen) == 1
