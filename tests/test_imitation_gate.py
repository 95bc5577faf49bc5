"""Confidence-gated imitation and the search's tie-break (named variants beyond the paper):
which searches are decisive, two half-searches merged, a worker whose imitation loss counts
only the moves that passed, and ties broken at random among the most visited actions."""
from __future__ import annotations

import random
from collections import Counter

import numpy as np
import pytest
import torch

from env import new_game
from planner_service.mcts import search
from planner_service.settings import MCTSConfig, SearchResult, choose_action
from workers.actors import decisive, merge_halves, teaching_report
from workers.config import TrainConfig
from workers.losses import planner_imitation_loss
from workers.model import build_model
from workers.update import compute_replay_gradients
from workers.worker import Worker

torch.set_num_threads(1)
NOWHERE = "tcp://127.0.0.1:9"  # play_and_learn never talks to the server


def result(visits, q, action=None):
    action = choose_action(visits, q) if action is None else action
    return SearchResult(action, tuple(visits), tuple(q), 0, sum(visits))


def test_the_margin_gate_passes_a_clear_lead_of_visits_only():
    assert decisive(result([40, 10, 10, 10, 0, 5], [0.1] * 6), "margin", 0.2)
    assert not decisive(result([20, 16, 14, 15, 0, 10], [0.0] * 6), "margin", 0.2)
    # 75 visits, a lead of 15: exactly the bar.
    assert decisive(result([30, 15, 10, 10, 5, 5], [0.0] * 6), "margin", 0.2)
    assert decisive(result([75, 0, 0, 0, 0, 0], [0.0] * 6), "margin", 0.9)  # forced


def test_the_q_gap_gate_compares_the_choice_with_every_other_visited_action():
    assert decisive(result([20, 20, 20, 0, 0, 15], [0.3, -0.2, 0.0, 0.9, 0.9, -1.0]),
                    "q-gap", 0.25)   # the unvisited actions' Q does not count
    assert not decisive(result([20, 20, 20, 0, 0, 15], [0.3, 0.2, 0.0, 0, 0, -1.0]),
                        "q-gap", 0.25)
    assert decisive(result([0] * 6, [0.0] * 6), "none", 1.0)
    with pytest.raises(ValueError, match="unknown imitation gate"):
        decisive(result([3, 1, 0, 0, 0, 0], [0.0] * 6), "sometimes", 0.1)


def test_two_halves_merge_into_one_search_of_their_summed_visits():
    a = result([10, 5, 0, 0, 0, 0], [0.2, -0.4, 0, 0, 0, 0])
    b = result([4, 11, 0, 0, 0, 0], [0.5, 0.1, 0, 0, 0, 0])
    m = merge_halves(a, b, "lowest", np.random.default_rng(0))
    assert m.visits == (14, 16, 0, 0, 0, 0) and m.action == 1
    assert m.q_values[0] == pytest.approx((10 * 0.2 + 4 * 0.5) / 14)
    assert m.q_values[1] == pytest.approx((5 * -0.4 + 11 * 0.1) / 16)
    assert m.simulations == 30


def test_lowest_tie_break_is_the_old_rule_and_random_draws_among_the_tied_only():
    visits, q = [16, 14, 14, 16, 0, 16], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert choose_action(visits, q, "lowest") == 0
    rng = np.random.default_rng(1)
    picks = Counter(choose_action(visits, q, "random", lambda k: int(rng.integers(k)))
                    for _ in range(600))
    assert set(picks) == {0, 3, 5} and min(picks.values()) > 150
    # A higher Q among the most visited is no tie.
    assert choose_action([16, 14, 14, 16, 0, 16], [0, 0, 0, 0.2, 0, 0], "random",
                         lambda k: 0) == 3
    with pytest.raises(ValueError, match="needs a draw"):
        choose_action(visits, q, "random")
    with pytest.raises(ValueError, match="tie_break"):
        MCTSConfig(tie_break="first")


@pytest.mark.parametrize("engine", ["jit", "python"])
def test_random_tie_break_spreads_the_quiet_choice_over_the_tied_actions(engine):
    # A quiet start against nothing in reach: every root value is about 0, and the lowest
    # index rule makes the choice Stop-heavy; random ties do not.
    state = new_game("mini", 3)
    lowest = MCTSConfig(rollouts=12, depth=2, engine=engine)
    spread = MCTSConfig(rollouts=12, depth=2, engine=engine, tie_break="random")
    by_lowest = Counter(search(state, 0, lowest, random.Random(s)).action for s in range(40))
    by_random = Counter(search(state, 0, spread, random.Random(s)).action for s in range(40))
    assert by_lowest[0] > by_random[0]
    assert len(by_random) > len(by_lowest) or by_random[0] < 40 // 2


def _demonstrator(**changes) -> Worker:
    cfg = TrainConfig(**{"envs_per_worker": 2, "t_max": 12, "rollouts": 8, "depth": 3,
                         **changes})
    return Worker(cfg, "demonstrator", "d", NOWHERE, seed=4)


@pytest.mark.parametrize("gate, threshold", [("margin", 0.3), ("q-gap", 0.05), ("halves", 0.0)])
def test_a_gated_demonstrator_imitates_only_the_moves_that_passed(gate, threshold):
    worker = _demonstrator(imitation_gate=gate, gate_threshold=threshold)
    segments, _, stats = worker.play_and_learn()
    targets = np.concatenate([s.targets for s in segments])
    actions = np.concatenate([s.actions for s in segments])
    passed = targets.sum(1) > 0
    assert teaching_report(worker.act).endswith(
        f"; {worker.act.imitated} of the {worker.act.moves} planned moves passed the "
        f"imitation gate ({worker.act.imitated / worker.act.moves:.0%})")
    # A passing row is the one-hot of the action taken, a failing row is all zero.
    np.testing.assert_array_equal(targets[passed].argmax(1), actions[passed])
    assert set(np.unique(targets)) <= {0.0, 1.0}
    assert stats.imitated == pytest.approx(passed.mean())
    assert worker.act.moves == len(actions) and worker.act.imitated == passed.sum()
    # The imitation term is the cross-entropy summed over the passing frames, over all frames.
    logits = worker.model(torch.from_numpy(np.concatenate([s.features for s in segments])
                                           )).logits.detach()
    expected = (planner_imitation_loss(logits[passed], torch.from_numpy(actions[passed]))
                * passed.sum() / len(actions)) if passed.any() else torch.zeros(())
    assert stats.imitation == pytest.approx(float(expected), rel=1e-4, abs=1e-6)


def test_a_floor_keeps_the_moves_that_fail_the_gate_at_its_weight():
    # Same worker seed as the gate alone: the same games, moves and gate decisions.
    gated = _demonstrator(imitation_gate="q-gap", gate_threshold=0.05, t_max=30,
                         depth=10)
    floored = _demonstrator(imitation_gate="q-gap", gate_threshold=0.05, t_max=30,
                           depth=10, gate_floor=0.25)
    (gated_segments, _, _), (segments, _, stats) = (gated.play_and_learn(),
                                                     floored.play_and_learn())
    base = np.concatenate([s.targets for s in gated_segments])
    targets = np.concatenate([s.targets for s in segments])
    actions = np.concatenate([s.actions for s in segments])
    passed = base.sum(1) > 0
    assert 0 < passed.sum() < len(passed)  # both kinds of moves are in the batch
    np.testing.assert_array_equal(targets[passed], base[passed])
    # A failing move is imitated towards the action taken, at a quarter of the weight.
    np.testing.assert_array_equal(targets[~passed], 0.25 * np.eye(6, dtype=np.float32)[
        actions[~passed]])
    assert stats.imitated == pytest.approx(passed.mean())  # the share at full weight
    logits = floored.model(torch.from_numpy(np.concatenate([s.features for s in segments])
                                            )).logits.detach()
    nll = -torch.log_softmax(logits, 1)[torch.arange(len(actions)),
                                        torch.from_numpy(actions)]
    weights = torch.from_numpy(np.where(passed, 1.0, 0.25).astype(np.float32))
    assert stats.imitation == pytest.approx(float((weights * nll).mean()), rel=1e-4)
    gated.close()
    floored.close()


def test_a_replayed_update_reports_the_share_imitated_at_full_weight():
    model = build_model(8)
    features = np.zeros((4, 28, 8, 8), np.float32)
    targets = np.eye(6, dtype=np.float32)[[0, 1, 2, 3]]
    targets[2:] *= 0.1  # two rows below the gate, at the floor's weight
    _, stats = compute_replay_gradients(model, features, targets, TrainConfig())
    assert stats.imitated == 0.5


def test_an_ungated_demonstrator_imitates_every_move_and_a3c_none():
    _, _, stats = _demonstrator().play_and_learn()
    assert stats.imitated == 1.0
    a3c = Worker(TrainConfig(envs_per_worker=2, t_max=5), "a3c", "a", NOWHERE, seed=4)
    assert a3c.play_and_learn()[2].imitated == 0.0


def test_gates_are_checked_where_they_cannot_work():
    with pytest.raises(ValueError, match="imitation_gate"):
        TrainConfig(imitation_gate="halves", demonstrator_agent="rule-based")
    with pytest.raises(ValueError, match="rollouts >= 2"):
        TrainConfig(imitation_gate="halves", rollouts=1)
    with pytest.raises(ValueError, match="imitation_gate"):
        TrainConfig(imitation_gate="often")
    with pytest.raises(ValueError, match="gate_threshold"):
        TrainConfig(imitation_gate="margin", gate_threshold=-0.1)
    with pytest.raises(ValueError, match="set one"):
        TrainConfig(gate_floor=0.1)  # a floor without a gate
    with pytest.raises(ValueError, match="gate_floor"):
        TrainConfig(imitation_gate="q-gap", gate_floor=1.0)


def test_the_tie_break_travels_to_the_planner_service_and_in_agent_specs():
    from planner_service.agent import parse_spec
    from planner_service.wire import SETTING_TYPES

    assert set(SETTING_TYPES) == set(MCTSConfig.field_names()) - {"seed"}
    assert parse_spec("75:random-ties").tie_break == "random"
    assert parse_spec("75").tie_break == "lowest"


def _column_critic(n: int):
    """A stand-in critic that values being further right: the column of the agent's own
    position plane (plane 8), over the board size."""
    calls = []

    def value_fn(features):
        calls.append(len(features))
        cols = np.array([np.argwhere(f[8] > 0)[0][1] if f[8].any() else 0 for f in features])
        return cols / n
    return value_fn, calls


@pytest.mark.parametrize("depth", [0, 1])
def test_a_leaf_valued_search_follows_the_critic_where_no_outcome_is_in_reach(depth):
    from env.constants import RIGHT

    state = new_game("mini", 3, layout="main-diagonal")
    me = next(a.id for a in state.agents if a.position == 1 * 8 + 1)  # the top-left corner
    value_fn, calls = _column_critic(8)
    config = MCTSConfig(rollouts=40, depth=depth, leaf_value=True, policy_batch=8)
    assert not config.compiled
    result = search(state, me, config, random.Random(0), value_fn=value_fn)
    assert result.action == RIGHT
    assert sum(calls) == 40 and max(calls) <= 8   # one critic call per wave of 8
    # Without the critic every leaf is worth 0 and the values tie.
    plain = search(state, me, MCTSConfig(rollouts=40, depth=depth, engine="python"),
                   random.Random(0))
    assert max(plain.q_values) == min(q for q, v in zip(plain.q_values, plain.visits) if v)


def test_a_leaf_value_needs_a_critic_and_the_in_process_planner():
    state = new_game("mini", 3)
    with pytest.raises(ValueError, match="value_fn"):
        search(state, 0, MCTSConfig(rollouts=4, leaf_value=True), random.Random(0))
    with pytest.raises(ValueError, match="leaf value"):
        MCTSConfig(leaf_value=True, engine="jit")
    with pytest.raises(ValueError, match="leaf_value"):
        TrainConfig(leaf_value=True, planner="tcp://127.0.0.1:5600")
    from planner_service.wire import WireError, _config
    with pytest.raises(WireError, match="critic"):
        _config(MCTSConfig(), {"leaf_value": True})


def test_a_demonstrator_plans_with_its_own_critic_at_the_leaves():
    worker = _demonstrator(leaf_value=True)
    calls = []
    critic = worker.act.value_fn
    worker.act.value_fn = lambda x: calls.append(len(x)) or critic(x)
    segments, _, stats = worker.play_and_learn()
    assert calls and sum(len(s) for s in segments) > 0 and np.isfinite(stats.total)


def test_a_fallback_is_parsed_from_the_agent_spec():
    from planner_service.agent import Fallback, make_mcts_agent, split_fallback

    assert split_fallback("75:fallback-rule-based:qgap0.05:d20") == (
        "75:d20", Fallback("rule-based", "q-gap", 0.05))
    assert split_fallback("75:fallback-static:margin0.3") == ("75", Fallback("static", "margin",
                                                                               0.3))
    assert split_fallback("75:d20") == ("75:d20", None)
    with pytest.raises(ValueError, match="without a fallback"):
        split_fallback("75:qgap0.1")
    with pytest.raises(ValueError, match="needs a number"):
        split_fallback("75:fallback-static:qgapx")
    with pytest.raises(ValueError, match="unknown fallback agent"):
        make_mcts_agent("75:fallback-nobody", 0)


@pytest.mark.parametrize("threshold, falls_back", [(10.0, True), (-10.0, False)])
def test_the_planner_agent_acts_as_its_fallback_where_the_search_is_not_decisive(
        threshold, falls_back):
    from env.agents import ask, make_agent
    from env.observe import observe

    agent = make_agent(f"mcts:20:d2:fallback-static:qgap{threshold}", seed=1)
    plain = make_agent("mcts:20:d2", seed=1)
    state = new_game("mini", 5)
    for a in (agent, plain):
        a.init_agent(0, state.config)
        a.reset()
    chosen = [int(ask(agent, observe(state, 0), state)) for _ in range(6)]
    searched = [int(ask(plain, observe(state, 0), state)) for _ in range(6)]
    if falls_back:   # no search clears a gap of 10: always Static's Stop
        assert chosen == [0] * 6 and agent.fell_back == agent.moves == 6
    else:            # every search clears -10: the search's own choices
        assert chosen == searched and agent.fell_back == 0


def test_a_demonstrator_with_a_fallback_teaches_the_fallbacks_moves():
    worker = _demonstrator(demonstrator_fallback="static", fallback_threshold=10.0)
    segments, _, stats = worker.play_and_learn()
    actions = np.concatenate([s.actions for s in segments])
    assert (actions == 0).all() and worker.act.fell_back == worker.act.moves == len(actions)
    assert stats.imitated == 1.0
    n = len(actions)  # the worker's last log line says it (`workers.actors.teaching_report`)
    assert teaching_report(worker.act) == (f"; the fallback agent chose {n} of the {n} moves "
                                           f"planned (100%)")
    with pytest.raises(ValueError, match="demonstrator_fallback"):
        TrainConfig(demonstrator_fallback="static", imitation_gate="margin")
    with pytest.raises(ValueError, match="demonstrator_fallback"):
        TrainConfig(demonstrator_fallback="nobody")
