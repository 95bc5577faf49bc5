"""The compiled search with policy rollouts (`planner_service.jit_policy`, PI-A3C-NN): its
planes are the reference encoder's, it follows the policy it is given, it batches the calls
as the Python engine does, and both engines estimate the same root values."""
from __future__ import annotations

import random

import numpy as np
import pytest

import env
from env.compiled.kernel import pack
from env.compiled.kernel_obs import StatePlanes
from env.constants import DOWN, LAY_BOMB, LEFT, RIGHT, STOP
from env.features import FeatureEncoder
from env.rules import step
from planner_service.mcts import MCTSConfig, distinct_actions, search
from test_mcts import ESCAPE, make_state


def _random_states(config: str, seeds, per_game: int = 400):
    """States of random games (more bombs than uniform play lays), in order."""
    for seed in seeds:
        rng = random.Random(seed)
        state = env.new_game(config, seed)
        for _ in range(per_game):
            yield state
            result = step(state, [rng.choices(range(6), [1, 1, 1, 1, 1, 3])[0]
                                  for _ in state.agents])
            if result.done:
                break
            state = result.state


@pytest.mark.parametrize("config, seeds", [("mini", range(6)), ("OneVsOne-v0", range(3)),
                                           ("ffa", range(2)), ("team", range(2))])
def test_state_planes_equal_the_reference_encode_state(config, seeds):
    # Many states at once, observers in turn, fog in `team`: what the planner's policy
    # rollouts feed the network must be what `FeatureEncoder.encode_state` writes.
    states = list(_random_states(config, seeds))
    packed = np.stack([pack(s) for s in states])
    rows = np.arange(len(states), dtype=np.int64)[::-1].copy()  # any order of rows
    n = states[0].config.board_size
    for me in range(states[0].config.num_agents):
        ref = FeatureEncoder(states[0].config, me)
        fast = np.zeros((len(states), 28, n, n), np.float32)
        StatePlanes(states[0].config, me).encode_rows(packed, rows, len(rows), fast)
        for j, i in enumerate(rows):
            np.testing.assert_array_equal(fast[j], ref.encode_state(states[i]),
                                          err_msg=f"{config} observer {me} state {i}")
    with pytest.raises(ValueError, match="float32"):
        StatePlanes(states[0].config, 0).encode_rows(packed, rows, 3, np.zeros((2, 28, n, n),
                                                                              np.float32))


def _fixed(action_probs):
    probs = np.asarray(action_probs, np.float32)

    def policy(features):
        return np.tile(probs, (len(features), 1))
    return policy


def test_the_policy_rollouts_follow_the_policy():
    # Our agent beside its own bomb (two steps to go), one step from cover (DOWN), four
    # distinct root actions (Stop, Down, Left into the bomb, Right) and four simulations:
    # each root action is expanded once and followed by one rollout. A root Stop dies when
    # the rollout Stops too and lives when it walks DOWN; a root Down lives either way.
    s = make_state(ESCAPE, [(1, 2, 2), (6, 6, 2)], bombs=[(1, 1, 2, 3, 0)])
    stop, down = [1, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0]
    for engine in ("jit", "python"):
        cfg = MCTSConfig(rollouts=4, depth=6, rollout_policy="policy", engine=engine)
        for seed in range(3):
            q_stop = search(s, 0, cfg, seed, policy_fn=_fixed(stop)).q_values
            q_down = search(s, 0, cfg, seed, policy_fn=_fixed(down)).q_values
            assert q_stop[STOP] == pytest.approx(-0.95) and q_stop[DOWN] == 0.0, q_stop
            assert q_down[STOP] == 0.0 and q_down[DOWN] == 0.0, (engine, q_down)
            assert q_stop[RIGHT] == q_down[RIGHT] == pytest.approx(-0.95)  # walled in
            # A negative entry beside a positive one counts as 0: the same as `down`.
            q_neg = search(s, 0, cfg, seed, policy_fn=_fixed([-1, 0, 1, 0, 0, 0])).q_values
            assert q_neg == q_down, (engine, q_neg, q_down)


def _down_in_row_1(features):
    """A policy that depends on the state: DOWN while our agent (plane 8) is in row 1, else
    Stop. Each rollout must get the row of its own state."""
    n = features.shape[-1]
    rows = features[:, 8].reshape(len(features), -1).argmax(1) // n
    probs = np.zeros((len(features), 6), np.float32)
    probs[np.arange(len(features)), np.where(rows == 1, DOWN, STOP)] = 1.0
    return probs


def test_each_rollout_gets_its_own_states_probabilities():
    # As above, with a policy that reads the state: a root Stop or a root Left (into the
    # bomb: the agent stays) is followed by DOWN from row 1 and lives; a root Down Stops in
    # cover and lives; a root Right (walled in below) dies. Rows given to the wrong rollouts
    # would Stop in row 1 and die.
    s = make_state(ESCAPE, [(1, 2, 2), (6, 6, 2)], bombs=[(1, 1, 2, 3, 0)])
    for engine in ("jit", "python"):
        for batch in (1, 8):
            cfg = MCTSConfig(rollouts=4, depth=6, rollout_policy="policy", engine=engine,
                             policy_batch=batch)
            for seed in range(3):
                r = search(s, 0, cfg, seed, policy_fn=_down_in_row_1)
                q = r.q_values
                assert (q[STOP], q[DOWN], q[LEFT]) == (0.0, 0.0, 0.0), (engine, batch, q)
                assert q[RIGHT] == pytest.approx(-0.95)
                assert sum(r.visits) == r.simulations == 4


@pytest.mark.parametrize("probs", [[0.7, 0.06, 0.06, 0.06, 0.06, 0.06],
                                   [0.1, 0.1, 0.1, 0.1, 0.1, 0.5]])
def test_both_engines_agree_on_the_root_values_with_policy_rollouts(probs):
    # Same algorithm, different random streams: averaged over seeds the root Q values of
    # the compiled and the Python policy search estimate the same expectations.
    s = env.new_game("mini", seed=9)
    for _ in range(6):
        s = env.step(s, [LAY_BOMB if s.step_count == 2 else RIGHT, STOP]).state
    runs = {e: [search(s, 0, MCTSConfig(rollouts=200, depth=8, engine=e,
                                        rollout_policy="policy"), k, policy_fn=_fixed(probs))
                for k in range(4)]
            for e in ("jit", "python")}
    for a in distinct_actions(s, 0):
        q = {e: np.mean([r.q_values[a] for r in rs]) for e, rs in runs.items()}
        assert abs(q["jit"] - q["python"]) < 0.12, (a, q)
    for rs in runs.values():  # every simulation visits exactly one root child
        assert all(sum(r.visits) == r.simulations == 200 for r in rs)


def test_calls_are_batched_by_wave_and_checked():
    s = env.new_game("mini", seed=8)
    sizes = []
    encoder = FeatureEncoder(s.config, 0)

    def recording(features):
        sizes.append(len(features))
        assert features.dtype == np.float32 and features.shape[1:] == (28, 8, 8)
        # Every rollout state fed to the network has our agent alive on the board.
        me = features[:, 8]
        assert (me.reshape(len(features), -1).sum(1) == 1).all()
        return np.full((len(features), 6), 1 / 6, np.float32)

    cfg = MCTSConfig(rollouts=40, depth=5, rollout_policy="policy", policy_batch=16)
    r = search(s, 0, cfg, 0, policy_fn=recording)
    assert r.simulations == 40 and max(sizes) > 8 and max(sizes) <= 16
    assert len(sizes) <= 3 * 5  # waves of 16, 16, 8: at most one call per wave and step
    again = search(s, 0, cfg, 0, policy_fn=recording)
    assert (again.visits, again.q_values) == (r.visits, r.q_values)  # one seed, one search
    # The planes at the root, as a check that the encoder sees this game's state.
    assert encoder.encode_state(s)[8].sum() == 1

    def wrong(features):
        return np.ones((len(features), 5), np.float32)

    with pytest.raises(ValueError, match="policy_fn returned shape"):
        search(s, 0, cfg, 0, policy_fn=wrong)
    with pytest.raises(ValueError, match="policy_fn"):
        search(s, 0, cfg, 0)


def test_zero_and_negative_probabilities_fall_back_to_uniform():
    # A network's output is normalised by the caller; the search must not stall or pick an
    # action index out of range on a degenerate row.
    s = env.new_game("mini", seed=3)
    cfg = MCTSConfig(rollouts=24, depth=6, rollout_policy="policy")
    for probs in ([0, 0, 0, 0, 0, 0], [-1, 0, 0, 0, 0, 0]):
        r = search(s, 0, cfg, 0, policy_fn=_fixed(probs))
        assert r.simulations == 24 and 0 <= r.action < 6
    with pytest.raises(ValueError, match="finite"):
        search(s, 0, cfg, 0, policy_fn=_fixed([np.nan, 0, 0, 0, 0, 1]))


def test_a_time_budget_stops_between_waves():
    s = env.new_game("mini", seed=5)
    cfg = MCTSConfig(budget_ms=30.0, depth=6, rollout_policy="policy", policy_batch=8)
    search(s, 0, cfg, 0, policy_fn=_fixed([1 / 6] * 6))  # compiled (or loaded) first
    r = search(s, 0, cfg, 0, policy_fn=_fixed([1 / 6] * 6))
    # The first wave always runs; a loaded machine may stretch one wave, not ten.
    assert r.simulations >= 8 and r.simulations % 8 == 0 and r.elapsed_s < 5.0
    assert sum(r.visits) == r.simulations


def test_the_progress_leaf_values_undecided_policy_rollouts_alike_in_both_engines():
    # Mini's first state, nothing within reach: without the leaf every root value is 0;
    # with it, undecided rollouts are worth how much nearer the enemy they began, and both
    # engines estimate the same values (a wrong start cell or end state would not).
    s = env.new_game("mini", seed=0)
    base = MCTSConfig(rollouts=40, depth=4, rollout_policy="policy", engine="jit")
    plain = search(s, 0, base, 0, policy_fn=_fixed([1 / 6] * 6))
    assert all(q == 0.0 for q in plain.q_values)
    leafy = MCTSConfig(rollouts=150, depth=4, rollout_policy="policy", leaf_progress=0.5)
    runs = {e: [search(s, 0, MCTSConfig(**{**leafy.to_dict(), "engine": e}), k,
                       policy_fn=_fixed([0.1, 0.3, 0.3, 0.1, 0.1, 0.1])) for k in range(4)]
            for e in ("jit", "python")}
    moves = [a for a in distinct_actions(s, 0) if a != STOP]
    for a in distinct_actions(s, 0):
        q = {e: np.mean([r.q_values[a] for r in rs]) for e, rs in runs.items()}
        assert abs(q["jit"] - q["python"]) < 0.05, (a, q)
    assert any(np.mean([r.q_values[a] for r in runs["jit"]]) > 0.01 for a in moves)
