"""The game runner and ``pi-a3c play``: records, match statistics, seeding, processes."""
from __future__ import annotations

import dataclasses
import io
import json

import pytest
from click.testing import CliRunner

from cli import main
from env.agents import Agent, make_agent
from env.config import get_config
from env.constants import LAY_BOMB, Result
from env.play import GameRecord, game_seed, play_game, run_games, text_renderer


class StateWatcher(Agent):
    """A real agent that plans on the true state: it records what it was given and stops."""

    name = "watcher"
    wants_state = True

    def __init__(self, seed=None):
        super().__init__(seed)
        self.seen = []
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def act(self, observation, state=None) -> int:
        self.seen.append((observation["step_count"], state))
        return 0


class BombOnce(Agent):
    """Lays one bomb at the first step, then stands on it: a sure suicide."""

    name = "bomb-once"

    def act(self, observation, state=None) -> int:
        return LAY_BOMB if observation["step_count"] == 0 else 0


def test_static_against_static_runs_to_the_step_limit_as_a_tie():
    record = play_game("OneVsOne-v0", [make_agent("static"), make_agent("static")], seed=0)
    assert record.steps == 800 and record.result == Result.Tie
    assert record.outcome_of(0) == record.outcome_of(1) == "tie"
    assert record.decisions == [800, 800] and record.deaths == {}
    assert len(record.actions) == 800


def test_state_is_given_to_agents_that_want_it_and_observations_are_theirs():
    watcher = StateWatcher()
    record = play_game("mini", [watcher, BombOnce()], seed=3)
    assert watcher.resets == 1 and watcher.agent_id == 0
    assert [step for step, _ in watcher.seen] == list(range(record.steps))
    assert all(state is not None and state.step_count == step for step, state in watcher.seen)


def test_a_self_inflicted_death_is_a_suicide_and_a_loss():
    record = play_game("mini", [BombOnce(), make_agent("static")], seed=0)
    assert record.steps == 10  # the bomb laid in step 1 goes off in step 10
    assert record.deaths == {0: [0]} and record.suicides == [0]
    assert record.outcome_of(0) == "loss" and record.outcome_of(1) == "win"
    assert record.winners == [1] and record.rewards == [-1, 1]


def test_agents_are_initialised_and_reset_every_game():
    watcher = StateWatcher()
    for i in range(3):
        play_game("mini", [make_agent("static"), watcher], seed=i)
    assert watcher.resets == 3 and watcher.agent_id == 1


def test_wrong_number_of_agents_is_refused():
    with pytest.raises(ValueError, match="needs 2 agents"):
        play_game("mini", [make_agent("static")], seed=0)
    with pytest.raises(ValueError, match="needs 4 agents"):
        run_games("ffa", ["static", "static"], 1, seed=0)
    with pytest.raises(ValueError, match="unknown agent"):
        run_games("mini", ["static", "nobody"], 1, seed=0)


def test_match_counts_add_up_per_slot():
    stats = run_games("mini", ["random", "static"], 30, seed=1)
    assert stats.games == 30 and len(stats.lengths) == 30
    for s in stats.slots:
        assert s.wins + s.ties + s.losses == 30
        assert s.suicides <= s.deaths
    me, static = stats.slots
    assert me.wins == static.losses and me.losses == static.wins and me.ties == static.ties
    assert static.suicides == 0  # it never lays a bomb
    assert me.suicides > 15  # the random agent blows itself up in most games
    # Every flame on the board is the random agent's, so each of its deaths is a suicide by
    # the paper's count; the blast-only count misses those where it walked into its flames.
    assert me.suicides == me.deaths and me.suicides_blast <= me.suicides
    assert stats.to_dict()["slots"][0]["suicides_blast"] == me.suicides_blast
    assert stats.mean_length == sum(stats.lengths) / 30
    summary = stats.summary()
    assert "slot 0 (random)" in summary and "suicides" in summary


def test_games_are_seeded_by_index_and_reproducible():
    seen = []
    a = run_games("mini", ["rule-based", "random"], 6, seed=7,
                  on_game=lambda i, r: seen.append((i, r.seed, r.steps)))
    b = run_games("mini", ["rule-based", "random"], 6, seed=7)
    assert [i for i, _, _ in seen] == list(range(6))
    assert [s for _, s, _ in seen] == [game_seed(7, i) for i in range(6)]
    assert a.lengths == b.lengths
    assert [vars(s) | {"think_s": 0} for s in a.slots] == [vars(s) | {"think_s": 0}
                                                           for s in b.slots]
    assert len({game_seed(7, i) for i in range(6)}) == 6
    assert game_seed(7, 0, slot=0) != game_seed(7, 0, slot=1) != game_seed(7, 0)


def test_several_processes_give_the_serial_results():
    serial, parallel = [], []
    one = run_games("mini", ["rule-based", "random"], 6, seed=2,
                    on_game=lambda i, r: serial.append((r.seed, r.steps, r.result, r.deaths)))
    two = run_games("mini", ["rule-based", "random"], 6, seed=2, procs=2,
                    on_game=lambda i, r: parallel.append((r.seed, r.steps, r.result,
                                                          r.deaths)))
    assert parallel == serial
    for a, b in zip(one.slots, two.slots):
        assert (a.wins, a.ties, a.losses, a.deaths, a.suicides, a.decisions) == \
            (b.wins, b.ties, b.losses, b.deaths, b.suicides, b.decisions)
    # Two players: both are alive in every step until the game ends, so both decide in each.
    assert two.slots[0].decisions == two.slots[1].decisions == sum(two.lengths)


def test_a_modified_config_reaches_the_worker_processes():
    short = dataclasses.replace(get_config("mini"), max_steps=15)
    stats = run_games(short, ["static", "static"], 4, seed=0, procs=2)
    assert stats.lengths == [15] * 4 and stats.slots[0].ties == 4


def test_rendering_prints_every_frame_and_the_result():
    out = io.StringIO()
    record = play_game("mini", [BombOnce(), make_agent("static")], seed=0,
                       render=text_renderer(out, clear=False))
    text = out.getvalue()
    assert text.count("step ") == record.steps + 1
    assert "result: Win" in text
    with pytest.raises(ValueError, match="procs=1"):
        run_games("mini", ["static", "static"], 2, seed=0, procs=2,
                  render=text_renderer(out, clear=False))


@pytest.mark.parametrize("name", ["ffa", "team"])
def test_four_rule_based_agents_play_the_big_boards(name):
    # Shortened games: the point is fog (team) and four players, not the ending.
    cfg = dataclasses.replace(get_config(name), max_steps=60)
    agents = [make_agent("rule-based", seed=i) for i in range(4)]
    record = play_game(cfg, agents, seed=3)
    assert record.steps <= 60 and len(record.decisions) == 4
    assert all(d > 0 for d in record.decisions)


def test_record_outcomes_from_each_side():
    record = GameRecord("mini", 0, 5, Result.Win, [1], [-1, 1], {0: [1]}, [5, 5], [0, 0])
    assert record.outcome_of(0) == "loss" and record.outcome_of(1) == "win"
    assert record.suicides == []
    # Walked into its own flames: no blast that step, its own flames on the cell.
    walked = GameRecord("mini", 0, 5, Result.Win, [1], [-1, 1], {0: []}, [5, 5], [0, 0],
                        burned_by={0: [0]})
    assert walked.suicides == [0] and walked.suicides_blast == []


def test_cli_play_prints_counts_and_json():
    runner = CliRunner()
    result = runner.invoke(main, ["play", "--config", "mini", "--agents", "rule-based,static",
                                  "--games", "3", "--seed", "0"])
    assert result.exit_code == 0, result.output
    assert "win" in result.output and "suicides" in result.output
    result = runner.invoke(main, ["play", "--agents", "random,static", "--games", "4",
                                  "--json", "--procs", "2"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert data["games"] == 4 and [s["agent"] for s in data["slots"]] == ["random", "static"]
    assert all(s["wins"] + s["ties"] + s["losses"] == 4 for s in data["slots"])


def test_cli_play_renders_and_reports_bad_specs():
    runner = CliRunner()
    result = runner.invoke(main, ["play", "--agents", "random,static", "--games", "1",
                                  "--render", "--delay", "0", "--no-color"])
    assert result.exit_code == 0, result.output
    assert "step 0/" in result.output and "result:" in result.output
    result = runner.invoke(main, ["play", "--agents", "nobody,static", "--games", "1"])
    assert result.exit_code != 0 and "unknown agent" in result.output


class _Enough(Exception):
    pass


@pytest.mark.parametrize("procs", [1, 2])
def test_a_huge_match_streams_its_games(procs):
    # 10**21 games: the match hands games out as it goes (a job list of that size would
    # never fit); it is stopped after a few, quickly and without memory to speak of.
    import time
    import tracemalloc

    seen = []

    def on_game(i, record):
        seen.append(i)
        if len(seen) == 6:
            raise _Enough

    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(_Enough):
            run_games("mini", ["rule-based", "static"], 10**21, seed=0, procs=procs,
                      on_game=on_game)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert seen == list(range(6))
    assert time.perf_counter() - t0 < 60 and peak < 20 * 2**20


def test_in_order_bounded_keeps_order_and_its_window():
    import multiprocessing

    from env.play import in_order_bounded

    handed = []

    def jobs():
        for i in range(50):
            handed.append(i)
            yield i

    with multiprocessing.get_context("fork").Pool(2) as pool:
        out = []
        for value in in_order_bounded(pool, abs, jobs(), ahead=3):
            out.append(value)
            assert len(handed) - len(out) <= 3  # never more than the window handed out
    assert out == list(range(50))


def test_cli_play_help_lists_the_agent_kinds_and_seed_is_checked():
    help_text = CliRunner().invoke(main, ["play", "--help"]).output
    for kind in ("static", "random", "safe-random", "safe-static", "rule-based", "mcts:N[:options]",
                 "policy:RUN_DIR", "playground:package.module.Class"):
        assert kind in " ".join(help_text.split()), kind
    bad = CliRunner().invoke(main, ["play", "--seed", "-1", "--games", "1"])
    assert bad.exit_code == 2 and "'--seed'" in bad.output
