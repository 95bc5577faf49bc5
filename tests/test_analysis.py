"""The exact suicide analysis, checked against enumeration with the real `env.step`."""
from __future__ import annotations

import itertools
from fractions import Fraction

import pytest

import env
from env.analysis import (arrival_counts, blast_cells, corridor_state, describe,
                          random_boards, suicide_after_bomb)
from env.ascii import text_to_board
from env.constants import LAY_BOMB, STOP
from env.state import AgentState, Bomb, State


def _with_own_bomb(state: State, agent_id: int, life: int) -> State:
    """``state`` with a still bomb of ``life`` under ``agent_id`` (its strength, its id)."""
    a = state.agents[agent_id]
    return state.replace(bombs=(Bomb(a.position, life, a.blast_strength, 0, agent_id),))


def _joint(state: State, agent_id: int, action: int) -> list[int]:
    acts = [STOP] * len(state.agents)
    acts[agent_id] = action
    return acts


def _brute_force(state: State, agent_id: int, moves: int) -> tuple[int, list[int]]:
    """Every one of the 5**moves sequences played out with env.step: (deaths, end cells)."""
    deaths = 0
    ends = [0] * (state.config.board_size ** 2)
    for seq in itertools.product(range(5), repeat=moves):
        s = state
        for a in seq:
            s = env.step(s, _joint(s, agent_id, a)).state
        agent = s.agents[agent_id]
        deaths += not agent.alive
        ends[agent.position] += 1
    return deaths, ends


def _merged_enumeration(state: State, agent_id: int, moves: int) -> int:
    """Exact death count over all 5**moves sequences with env.step, merging equal states
    (so 9 moves stay cheap); equal to playing every sequence out."""
    layer = {state: 1}
    for _ in range(moves):
        nxt: dict[State, int] = {}
        for s, k in layer.items():
            for a in range(5):
                t = env.step(s, _joint(s, agent_id, a)).state
                nxt[t] = nxt.get(t, 0) + k
        layer = nxt
    return sum(k for s, k in layer.items() if not s.agents[agent_id].alive)


@pytest.mark.parametrize("config,seed,agent_id,life", [
    ("mini", 0, 0, 4), ("mini", 1, 1, 4), ("OneVsOne-v0", 2, 0, 5), ("ffa", 3, 2, 4),
])
def test_dp_equals_brute_force_with_env_step(config, seed, agent_id, life):
    s = _with_own_bomb(env.new_game(config, seed), agent_id, life)
    res = suicide_after_bomb(s, agent_id)
    assert res.moves == life
    deaths, ends = _brute_force(s, agent_id, life)
    assert res.deaths == deaths
    assert list(res.counts) == ends


def test_a_blocked_agent_always_dies():
    board, n = text_to_board("""
    # # # # # # # #
    # 0 # . . . . .
    # # # . . . . .
    . . . . . . . .
    . . . . . . . .
    . . . . . . . .
    . . . . . . 1 .
    . . . . . . . .
    """)
    cfg = env.get_config("OneVsOne-v0")
    agents = (AgentState(0, 9, True, 1, 2, False), AgentState(1, 6 * 8 + 6, True, 1, 2, False))
    s = State(cfg, 0, board, agents)
    s = env.step(s, [LAY_BOMB, STOP]).state
    res = suicide_after_bomb(s, 0)
    assert res.p_death == 1 and res.moves == 9 and res.counts[9] == 5 ** 9
    assert _merged_enumeration(s, 0, 9) == 5 ** 9


@pytest.mark.parametrize("config,seed", [("mini", 5), ("OneVsOne-v0", 6), ("ffa", 7)])
def test_fresh_board_nine_moves_match_env_step(config, seed):
    s0 = env.new_game(config, seed)
    for a in s0.agents:
        laid = env.step(s0, _joint(s0, a.id, LAY_BOMB)).state
        assert laid.bombs[0].life == 9
        res = suicide_after_bomb(laid, a.id)
        # Laying from the fresh state or analysing the state after the lay is the same.
        assert res == suicide_after_bomb(s0, a.id)
        assert res.deaths == _merged_enumeration(laid, a.id, 9)


def test_corridor_has_exactly_one_survivor_with_the_exit_above_cell_8():
    s = corridor_state(8)
    res = suicide_after_bomb(s, 0)
    assert res.total == 5 ** 9 and res.survivors == 1
    assert res.p_death == Fraction(5 ** 9 - 1, 5 ** 9)
    assert res.blast == frozenset(5 * 11 + c for c in range(10)) | {4 * 11, 6 * 11}
    assert res.deaths == _merged_enumeration(s, 0, 9)
    # The survivor's end cell is the exit.
    assert res.counts[4 * 11 + 8] == 1


def test_corridor_as_drawn_in_the_paper_has_no_survivor():
    s = corridor_state(9)
    res = suicide_after_bomb(s, 0)
    assert res.survivors == 0
    assert _merged_enumeration(s, 0, 9) == 5 ** 9


def test_blast_rays_stop_before_rigid_and_after_wood():
    board, n = text_to_board("""
    . . . . . . . .
    . . . + . . . .
    . . . . . . . .
    # . . 0 . . . +
    . . . . . . . .
    . . . # . . . .
    . . . . . . . .
    . . . . . . . .
    """)
    cells = blast_cells(board, n, 3 * 8 + 3, 10)
    rc = {divmod(c, n) for c in cells}
    assert rc == ({(3, c) for c in range(1, 8)} | {(1, 3), (2, 3), (4, 3)})


def test_arrival_counts_sum_to_all_sequences():
    s = env.new_game("ffa", 11)
    for a in s.agents:
        counts = arrival_counts(s.board, 11, a.position, 9)
        assert sum(counts) == 5 ** 9


def test_random_boards_average_and_reproducibility():
    a = random_boards("mini", 5, seed=3)
    b = random_boards("mini", 5, seed=3)
    assert len(a.results) == 10 and a.mean == b.mean
    assert 0 < a.mean < 1
    assert a.mean == sum(r.p_death for r in a.results) / 10


def test_describe_shows_the_exact_probability_and_board():
    s = corridor_state(8)
    text = describe(s, suicide_after_bomb(s, 0))
    assert "1953124/1953125" in text and "1 of 5^9" in text and "B" in text


def test_bad_agent_is_refused():
    s = env.new_game("mini", 0)
    with pytest.raises(ValueError, match="not in this state"):
        suicide_after_bomb(s, 3)


def test_describe_boards_reports_the_exact_mean_and_start_cells():
    from env.analysis import describe_boards
    text = describe_boards(random_boards("ffa", 3, seed=0))
    assert "config ffa: 3 random boards (seed 0)" in text and "exact:" in text
    assert "(1, 1)" in text and "(9, 9)" in text and "(n=3)" in text


def test_cli_analyze_suicide(tmp_path):
    import json

    from click.testing import CliRunner

    from cli import main
    runner = CliRunner()
    res = runner.invoke(main, ["analyze", "suicide", "--corridor"])
    assert res.exit_code == 0, res.output
    assert "exit one cell up from cell 8: 1 of 5^9" in res.output
    assert "exit one cell up from cell 9: 0 of 5^9" in res.output
    path = tmp_path / "s.json"
    state = env.new_game("mini", 4)
    path.write_text(json.dumps(env.state_to_dict(state)))
    res = runner.invoke(main, ["analyze", "suicide", "--state", str(path), "--agent", "1"])
    assert res.exit_code == 0, res.output
    p = suicide_after_bomb(state, 1).p_death
    assert f"{p.numerator}/{p.denominator}" in res.output
    res = runner.invoke(main, ["analyze", "suicide", "--config", "mini", "--boards", "3",
                               "--show-boards", "1"])
    assert res.exit_code == 0, res.output
    assert res.output.count("board 0:") == 2 and "mean P(dies" in res.output
    res = runner.invoke(main, ["analyze", "suicide", "--corridor", "--config", "mini"])
    assert res.exit_code != 0 and "exactly one of" in res.output
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"board": [[0]]}))
    res = runner.invoke(main, ["analyze", "suicide", "--state", str(bad)])
    assert res.exit_code != 0 and "agents" in res.output


def test_shown_boards_are_the_summarised_ones():
    from env.analysis import describe_boards
    summary = random_boards("ffa", 2, seed=9)
    text = describe_boards(summary, show_boards=1)
    for r in summary.results[:4]:
        assert f"= {r.p_death.numerator}/{r.p_death.denominator} =" in text
