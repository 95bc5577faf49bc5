"""``pi-a3c analyze policy``: a trained policy's action shares and its one-action games,
on real games with networks whose actor head is known."""
from __future__ import annotations

import math

import numpy as np
import pytest
from click.testing import CliRunner

from cli import main
from env import new_game, step
from env.constants import AGENT0, DOWN, LEFT, RIGHT, RIGID, STOP, UP, WOOD
from env.play import game_seed
from experiments.policy_actions import RepeatWatch, policy_actions
from tests.test_policy_agent import _checkpoint


def test_a_policy_that_ignores_the_board_plays_every_game_with_one_action(tmp_path):
    _checkpoint(tmp_path, np.array([0, 0, 0, 9, 0, 0], np.float32))  # Left, whatever it sees
    result = policy_actions(f"policy:{tmp_path}:greedy", "static", games=3, seed=1)
    assert result.counts[3] == result.moves > 0
    assert result.one_action_games == 3 and result.ties == 3  # it walks into a wall
    assert result.shares[3] == 1.0


def test_a_sampled_uniform_policy_spreads_its_moves_and_the_cli_says_so(tmp_path):
    _checkpoint(tmp_path, np.zeros(6, np.float32))
    result = policy_actions(f"policy:{tmp_path}:sample", "static", games=3, seed=1)
    assert result.one_action_games == 0
    assert all(share > 0 for share in result.shares) and result.wins + result.ties + \
        result.losses == 3
    out = CliRunner().invoke(main, ["analyze", "policy", str(tmp_path), "--mode", "sample",
                                    "--games", "2"])
    assert out.exit_code == 0, out.output
    assert "action shares: stop " in out.output and "of 2" in out.output
    missing = CliRunner().invoke(main, ["analyze", "policy", str(tmp_path / "nope")])
    assert missing.exit_code != 0


def test_a_policy_stuck_against_a_wall_is_counted_as_a_game_whose_state_came_back(tmp_path):
    _checkpoint(tmp_path, np.array([0, 0, 0, 9, 0, 0], np.float32))
    result = policy_actions(f"policy:{tmp_path}:greedy", "static", games=3, seed=1)
    assert result.ties == 3
    # It walks left until it cannot: the state first comes back on the step after the
    # last move that moved it, one more than the cells it could walk.
    expected = []
    for index in range(3):
        state = new_game("mini", game_seed(1, index))
        n, cell = state.config.board_size, state.agents[0].position
        free = 0
        while cell % n > 0 and state.board[cell - 1] not in (RIGID, WOOD) \
                and state.board[cell - 1] < AGENT0:  # walls, wood and the other agent stop it
            cell, free = cell - 1, free + 1
        expected.append(free + 1)
    assert result.repeat_steps == expected
    assert result.cycle_lengths == [1, 1, 1]  # pushing against a wall changes nothing
    line = result.summary().splitlines()[-1]
    assert line.startswith("  games whose state came back (for a greedy policy against "
                           "Static a cycle to the end): 3 of 3, first at step")
    assert line.endswith("; cycle lengths (steps): 1 in 3")


def test_repeat_watch_notes_the_first_step_that_returns_to_an_earlier_state():
    state = new_game("mini", seed=3)
    watch = RepeatWatch()
    watch(state, None)
    back = {UP: DOWN, DOWN: UP, LEFT: RIGHT, RIGHT: LEFT}
    start = state.agents[0].position
    move = next(a for a in back if step(state, (a, STOP)).state.agents[0].position != start)
    moved = step(state, (move, STOP)).state
    watch(moved, None)
    assert watch.first_repeat is None  # a new position is a new state
    returned = step(moved, (back[move], STOP)).state
    assert returned.agents[0].position == start and returned.step_count == 2
    watch(returned, None)
    assert watch.first_repeat == 2  # the same board as at step 0, the step count aside
    assert watch.cycle_length == 2  # there and back
    watch(step(returned, (move, STOP)).state, None)
    assert watch.first_repeat == 2 and watch.cycle_length == 2  # the first repeat is kept


def test_a_watch_of_an_agents_recent_cells_counts_a_repeat_only_when_they_repeat_too():
    # Back and forth between two cells: the state repeats at step 2, but what a
    # recent-cells network sees (the state and its last 6 cells) only once six steps of
    # the walk fill its history: at step 8, the state and history of step 6.
    state = new_game("mini", seed=3)
    plain, recent = RepeatWatch(), RepeatWatch(recent_of=0)
    back = {UP: DOWN, DOWN: UP, LEFT: RIGHT, RIGHT: LEFT}
    start = state.agents[0].position
    move = next(a for a in back if step(state, (a, STOP)).state.agents[0].position != start)
    for t in range(10):
        plain(state, None)
        recent(state, None)
        state = step(state, (move if t % 2 == 0 else back[move], STOP)).state
    assert (plain.first_repeat, plain.cycle_length) == (2, 2)
    assert (recent.first_repeat, recent.cycle_length) == (8, 2)


def test_a_teacher_asked_in_the_policys_states_agrees_when_it_is_the_same_policy(tmp_path):
    bias = np.array([0, 0, 0, 9, 0, 0], np.float32)  # Left, whatever it sees
    _checkpoint(tmp_path, bias)
    spec = f"policy:{tmp_path}:greedy"
    plain = policy_actions(spec, "static", games=3, seed=1)
    result = policy_actions(spec, "static", games=3, seed=1, teacher=spec)
    assert result.lengths == plain.lengths and result.counts == plain.counts  # same games
    t = result.teacher
    assert sum(t.moves) == result.moves and t.agreement() == 1.0
    p_left = math.exp(9) / (math.exp(9) + 5)
    assert t.cross_entropy() == pytest.approx(-math.log(p_left), rel=1e-4)
    assert t.marginal_entropy() == 0.0  # one choice only
    # Static never bombs and the policy does not either: every state is quiet.
    assert t.moves[1] == 0 and t.choices[0][LEFT] == result.moves


def test_a_teacher_that_never_chooses_the_policys_move_costs_its_probability(tmp_path):
    _checkpoint(tmp_path, np.array([0, 0, 0, 9, 0, 0], np.float32))
    result = policy_actions(f"policy:{tmp_path}:greedy", "static", games=2, seed=1,
                            teacher="static")  # Stop, where the policy goes Left
    t = result.teacher
    assert t.agreement() == 0.0
    assert t.cross_entropy() == pytest.approx(math.log(math.exp(9) + 5), rel=1e-4)
    assert "played its choice in 0.0% (quiet 0.0%, other nan%)" in result.summary()


def test_a_search_teacher_gets_the_state_and_a_uniform_policy_costs_log_6(tmp_path):
    _checkpoint(tmp_path, np.zeros(6, np.float32))
    result = policy_actions(f"policy:{tmp_path}:sample", "rule-based", games=2, seed=2,
                            teacher="mcts:8:d2")
    t = result.teacher
    assert sum(t.moves) == result.moves > 0 and t.moves[1] > 0  # bombs were laid
    assert t.cross_entropy() == pytest.approx(math.log(6))
    assert sum(map(sum, t.choices)) == result.moves
    assert t.marginal_entropy() <= math.log(6) + 1e-9
    assert t.searched == result.moves and 0 <= t.decisive_agreed <= t.decisive <= t.searched
    assert sum(t.decisive_choices) == t.decisive
    assert "decisive searches (q-gap 0.1): " in result.summary()
    out = CliRunner().invoke(main, ["analyze", "policy", str(tmp_path), "--games", "1",
                                    "--teacher", "rule-based", "--opponent", "rule-based"])
    assert out.exit_code == 0, out.output
    assert "teacher rule-based, asked in the policy's own states" in out.output
    assert "the teacher's choices: stop " in out.output
    assert "decisive searches" not in out.output  # the rule-based agent does not search
    bad = CliRunner().invoke(main, ["analyze", "policy", str(tmp_path), "--games", "1",
                                    "--teacher", "nobody"])
    assert bad.exit_code != 0 and "unknown agent 'nobody'" in bad.output


def test_only_a_trained_policy_can_be_compared_with_a_teacher():
    with pytest.raises(ValueError, match="is not a policy"):
        policy_actions("static", "static", games=1, teacher="rule-based")
