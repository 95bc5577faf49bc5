"""Start layouts (adjacent, anti-diagonal, main-diagonal): naming them, choosing them, and
evaluation, summaries and plots that report every layout and every game evaluated."""
from __future__ import annotations

import collections
import csv

import numpy as np
import pytest

from env import get_config, new_game
from env.board import START_LAYOUTS, corners, layout_of_starts, start_layout
from env.ascii import board_to_text
from experiments.results import load_experiment
from experiments.summary import format_summary, summarize
from workers.config import TrainConfig, eval_games_of
from workers.evaluate import EvalResult, evaluate_model, layout_counts, layouts_of_games
from workers.launch.eval_loop import EVAL_COLUMNS, append_rows, counters_of, eval_rows
from workers.model import build_model


def test_the_twelve_ordered_corner_pairs_of_mini_name_three_layouts():
    n = 8
    names = collections.Counter(layout_of_starts([a, b], n) for a in corners(n)
                                for b in corners(n) if a != b)
    assert names == {"adjacent": 8, "anti-diagonal": 2, "main-diagonal": 2}
    assert layout_of_starts([(1, 1), (6, 6)], n) == "main-diagonal"
    assert layout_of_starts([(6, 6), (1, 1)], n) == "main-diagonal"
    assert layout_of_starts([(6, 1), (1, 6)], n) == "anti-diagonal"
    assert layout_of_starts([(1, 1), (1, 6)], n) == "adjacent"
    with pytest.raises(ValueError, match="not two corners"):
        layout_of_starts([(1, 1), (2, 2)], n)
    with pytest.raises(ValueError, match="two agents"):
        layout_of_starts([(1, 1)], n)


def test_a_chosen_layout_is_the_layout_the_board_starts_in():
    for layout in START_LAYOUTS:
        for seed in range(30):
            state = new_game("mini", seed, layout=layout)
            assert start_layout(state) == layout
    # The agents stand on their corners of the drawn board, with room to move.
    state = new_game("mini", 3, layout="main-diagonal")
    text = board_to_text(state.board, 8)
    rows = text.splitlines()
    assert {rows[1][1], rows[6][6]} == {"0", "1"}


def test_the_natural_draw_is_unchanged_and_two_in_three_games_start_adjacent():
    # Without a layout the reference's draws are the same as ever (the golden traces pin
    # them too), and mini's draw follows the 8/2/2 split of the ordered pairs.
    assert new_game("mini", 11) == new_game("mini", 11, layout=None)
    seen = collections.Counter(start_layout(new_game("mini", s)) for s in range(1200))
    assert abs(seen["adjacent"] / 1200 - 8 / 12) < 0.05
    assert abs(seen["main-diagonal"] / 1200 - 2 / 12) < 0.04
    assert abs(seen["anti-diagonal"] / 1200 - 2 / 12) < 0.04


def test_fixed_corner_and_four_player_games_refuse_a_layout_they_cannot_start_in():
    assert start_layout(new_game("OneVsOne-v0", 0)) == "main-diagonal"
    assert start_layout(new_game("OneVsOne-v0", 0, layout="main-diagonal")) == "main-diagonal"
    with pytest.raises(ValueError, match="always starts main-diagonal"):
        new_game("OneVsOne-v0", 0, layout="adjacent")
    with pytest.raises(ValueError, match="two-agent games"):
        new_game("ffa", 0, layout="adjacent")
    with pytest.raises(ValueError, match="unknown start layout"):
        new_game("mini", 0, layout="sideways")


def test_stratified_evaluation_plays_every_layout_alike_and_counts_each():
    assert layouts_of_games("mini", 7, "stratified") == [
        "adjacent", "anti-diagonal", "main-diagonal"] * 2 + ["adjacent"]
    assert layouts_of_games("mini", 3, "natural") == [None] * 3
    assert layouts_of_games("OneVsOne-v0", 3, "stratified") == [None] * 3
    model = build_model(8)
    model.eval()
    r = evaluate_model(model, "mini", "static", 9, "greedy", seed=5, layouts="stratified")
    assert [(name, games) for name, games, *_ in r.by_layout] == [
        ("adjacent", 3), ("anti-diagonal", 3), ("main-diagonal", 3)]
    for name, games, wins, ties, losses in r.by_layout:
        assert wins + ties + losses == games
    assert sum(b[2] for b in r.by_layout) == r.wins
    assert sum(b[3] for b in r.by_layout) == r.ties
    assert r.game == "mini"
    natural = evaluate_model(model, "mini", "static", 12, "sampled", seed=5)
    assert sum(b[1] for b in natural.by_layout) == 12
    one = evaluate_model(model, "1v1", "static", 4, "greedy", seed=5)
    assert one.game == "OneVsOne-v0" and [b[:2] for b in one.by_layout] == [
        ("main-diagonal", 4)]


def test_layout_counts_are_per_layout_in_order():
    reports = [{"result": r} for r in ("win", "loss", "tie", "win", "win")]
    layouts = ["main-diagonal", "adjacent", "adjacent", None, "main-diagonal"]
    assert layout_counts(layouts, reports) == (("adjacent", 2, 0, 1, 1),
                                               ("main-diagonal", 2, 2, 0, 0))


def test_eval_also_names_games_of_the_training_board_size_only():
    cfg = TrainConfig(eval_also="OneVsOne-v0, 1v1")
    assert eval_games_of(cfg) == ["mini", "OneVsOne-v0", "1v1"]
    with pytest.raises(ValueError, match="eval_also: ffa is 11x11"):
        TrainConfig(eval_also="ffa")
    with pytest.raises(ValueError, match="eval_also: unknown game config"):
        TrainConfig(eval_also="chess")
    with pytest.raises(ValueError, match="eval_layouts"):
        TrainConfig(eval_layouts="sideways")


def test_eval_rows_carry_the_game_and_each_layouts_win_rate(tmp_path):
    result = EvalResult("greedy", 6, 3, 2, 1, 0, 40.0, 0.2, 0, "mini",
                        (("adjacent", 2, 2, 0, 0), ("main-diagonal", 4, 1, 2, 1)))
    rows = eval_rows(7, counters_of(None), [result], 1, 0.5)
    path = tmp_path / "eval.csv"
    append_rows(path, rows)
    with path.open(newline="") as fh:
        (row,) = list(csv.DictReader(fh))
    assert tuple(row) == EVAL_COLUMNS
    assert row["game"] == "mini"
    assert float(row["win_rate_adjacent"]) == 1.0 and row["games_adjacent"] == "2"
    assert float(row["win_rate_main-diagonal"]) == 0.25
    assert row["win_rate_anti-diagonal"] == "" and row["games_anti-diagonal"] == ""


def _experiment_with_layouts(tmp_path):
    exp = tmp_path / "exp"
    for seed, main_wins in ((1, 1), (2, 3)):
        d = exp / "v" / f"seed-{seed}"
        d.mkdir(parents=True)
        for version in (10, 20):
            counters = counters_of({"total_uptime_s": version, "frames": 100 * version,
                                    "updates": version, "roles": {}})
            results = []
            for mode in ("greedy", "sampled"):
                results.append(EvalResult(mode, 9, 3 + 3 + main_wins, 0, 6 - main_wins, 0,
                                          30.0, 0.0, 0, "mini",
                                          (("adjacent", 3, 3, 0, 0), ("anti-diagonal", 3, 3, 0, 0),
                                           ("main-diagonal", 3, main_wins, 0, 3 - main_wins))))
                results.append(EvalResult(mode, 4, main_wins, 0, 4 - main_wins, 0, 30.0, 0.0,
                                          0, "OneVsOne-v0", (("main-diagonal", 4, main_wins, 0,
                                                              4 - main_wins),)))
            append_rows(d / "eval.csv", eval_rows(version, counters, results, 0, 0.1))
    return exp


def test_summaries_and_curves_split_out_layouts_and_the_other_games(tmp_path):
    exp = _experiment_with_layouts(tmp_path)
    run = load_experiment(exp)["v"][0]
    assert run.main_game == "mini" and run.eval_games() == ["mini", "OneVsOne-v0"]
    assert len(run.rows_of("greedy")) == 2 and len(run.rows_of("greedy", "OneVsOne-v0")) == 2
    x, y = run.eval_curve("greedy", "time", "win-main-diagonal")
    assert list(x) == [10.0, 20.0] and np.allclose(y, 1 / 3)
    x, y = run.eval_curve("greedy", "time", "win", "OneVsOne-v0")
    assert np.allclose(y, 1 / 4)
    s = summarize(exp)["variants"]["v"]["eval"]["greedy"]
    assert s["final_win_rate_by_layout"]["main-diagonal"]["mean"] == pytest.approx(2 / 3)
    assert s["final_win_rate_by_layout"]["adjacent"]["mean"] == pytest.approx(1.0)
    assert s["final_win_rate_by_game"]["OneVsOne-v0"]["mean"] == pytest.approx(0.5)
    # The training game's rate is not mixed with the other game's rows.
    assert s["final_win_rate"]["mean"] == pytest.approx((7 / 9 + 9 / 9) / 2)
    text = format_summary(summarize(exp))
    assert "final win rate by start layout and on the other games evaluated" in text
    assert "OneVsOne-v0" in text and "main-diagonal" in text


def test_the_plot_of_one_layout_has_evaluation_panels_only(tmp_path):
    pytest.importorskip("matplotlib")
    from experiments.plots import experiment_figure

    exp = _experiment_with_layouts(tmp_path)
    fig = experiment_figure(exp, "win-main-diagonal", "time")
    titles = [ax.get_title() for ax in fig.axes]
    assert len(titles) == 2 and all(t.startswith("evaluation") for t in titles)
    assert np.allclose(fig.axes[0].get_lines()[0].get_ydata(), 2 / 3)
    fig = experiment_figure(exp, "win", "time", game="1v1")
    assert "on OneVsOne-v0" in fig.axes[0].get_title()
    assert np.allclose(fig.axes[0].get_lines()[0].get_ydata(), 0.5)


def test_stratified_training_games_start_in_every_layout_alike():
    from workers.rollout import KernelMatch

    def layouts(stratified: bool, episodes: int = 300) -> list[str]:
        match = KernelMatch("mini", "static", 7, stratified=stratified)
        out = []
        for _ in range(episodes):
            out.append(match.episode_layout)
            match._new_episode()
        return out

    natural = collections.Counter(layouts(False))
    stratified = collections.Counter(layouts(True))
    # Natural: two in three adjacent (~200 of 300); stratified: ~100 each (binomial sd ~8).
    assert natural["adjacent"] > 170
    assert all(70 < stratified[name] < 130 for name in START_LAYOUTS), stratified
    # The same seed repeats its games, and the default draw is the one without the option.
    assert layouts(True, 30) == layouts(True, 30)
    plain = KernelMatch("mini", "static", 7)
    assert plain.episode_layout == layouts(False, 1)[0]


def test_stratified_training_is_refused_where_the_corners_are_not_drawn():
    assert TrainConfig(train_layouts="stratified").train_layouts == "stratified"
    with pytest.raises(ValueError, match="always starts in the same corners"):
        TrainConfig(game="OneVsOne-v0", train_layouts="stratified")
    with pytest.raises(ValueError, match="has 4 agents"):
        TrainConfig(game="ffa", train_layouts="stratified")
    with pytest.raises(ValueError, match="train_layouts must be one of"):
        TrainConfig(train_layouts="diagonal-only")
