"""The demonstrator diagnosis (`experiments.diagnose`): real games, real searches, real training."""
from __future__ import annotations

import numpy as np
import torch

from experiments.diagnose import (describe, distribution, entropy, offline_imitation,
                              planner_noise, record_planner, soft_floor, visit_shares)

# One intra-op thread, as every worker runs: two pools on a busy 2-core machine are ~10x slower.
torch.set_num_threads(1)


def test_a_record_holds_every_decision_and_the_replans_of_every_kth():
    rec = record_planner(games=2, rollouts=8, depth=4, seed=3, replan_every=5, replans=3)
    d = len(rec.actions)
    assert rec.features.shape == (d, 28, 8, 8)
    assert rec.visits.shape == rec.q_values.shape == (d, 6)
    assert rec.visits.sum(1).max() <= 8
    assert list(rec.replanned) == list(range(0, d, 5))
    assert rec.replans.shape == (len(rec.replanned), 3)
    assert len(rec.outcomes) == 2 and set(rec.outcomes) <= {"win", "tie", "loss"}
    assert sorted(set(rec.game.tolist())) == [0, 1]
    # The first state of a game is quiet (nothing laid yet).
    assert rec.quiet[0]
    noise = planner_noise(rec)
    assert 0.0 <= noise.agreement_quiet <= 1.0
    assert noise.states_quiet + noise.states_other == len(rec.replanned)


def test_offline_imitation_learns_a_fixed_rule_far_below_ln6():
    # A target the network can learn: the planner's record relabelled with a deterministic
    # function of the state (the agent's row parity picks the action). The held-out loss
    # must fall well under ln 6, so a flat loss on real planner data means noise, not a
    # network that cannot learn.
    rec = record_planner(games=3, rollouts=4, depth=2, seed=1, replans=0)
    rows = rec.features[:, 8].reshape(len(rec.actions), -1).argmax(1) // 8
    rec.actions = np.where(rows % 2 == 0, 1, 4).astype(np.int64)
    rec.quiet[:] = True
    points = offline_imitation(rec, steps=200, lr=1e-3, held_out=0.34, points=2)
    assert points[0].test_loss_quiet > 1.6
    assert points[-1].test_loss_quiet < 0.5


def test_offline_imitation_of_visit_shares_reaches_their_entropy_on_a_fixed_rule():
    # The soft target: visit shares that are a fixed function of the state (row parity
    # picks one of two distributions). Trained on them, the held-out soft cross-entropy
    # falls from about ln 6 towards the targets' own entropy (the floor) and far below the
    # state-blind mean target's; the report prints both floors.
    rec = record_planner(games=3, rollouts=4, depth=2, seed=1, replans=0)
    rows = rec.features[:, 8].reshape(len(rec.actions), -1).argmax(1) // 8
    a, b = np.array([6, 2, 0, 0, 0, 0]), np.array([0, 0, 0, 1, 7, 0])
    rec.visits = np.where((rows % 2 == 0)[:, None], a, b).astype(np.int64)
    rec.actions = rec.visits.argmax(1)
    rec.quiet[:] = True
    shares = visit_shares(rec)
    assert np.allclose(shares.sum(1), 1) and shares.max() == 0.875
    floor = soft_floor(rec, held_out=0.34)
    assert floor.entropy_quiet < floor.marginal_quiet - 0.3
    points = offline_imitation(rec, steps=300, lr=1e-3, held_out=0.34, points=2,
                               target="visits")
    assert points[0].test_loss_quiet > 1.5
    assert points[-1].test_loss_quiet < floor.entropy_quiet + 0.15 < floor.marginal_quiet
    text = describe(rec, None, {1e-3: points}, 0.0, "visits", floor)
    assert "visit shares, soft cross-entropy" in text and "state-blind" in text


def test_distribution_and_entropy():
    p = distribution(np.array([0, 0, 1, 5]))
    assert np.allclose(p, [0.5, 0.25, 0, 0, 0, 0.25])
    assert abs(entropy(np.full(6, 1 / 6)) - np.log(6)) < 1e-12
    assert "decisions in" in describe(record_planner(games=1, rollouts=2, depth=1, replans=0),
                                      None, {}, 0.0)


def test_an_agent_can_be_recorded_in_the_planners_place():
    # --demonstrator rule-based: the rule-based agent plays the learner's seat and its
    # choices are recorded (it beats Static in every game, bombing on the way); the search
    # columns are zeros, and every 10th state is asked again of fresh agents (other seeds,
    # no memory). Its choices are a learnable function of the state: a short offline
    # imitation goes well below the entropy of their marginal.
    rec = record_planner(games=6, seed=2, demonstrator="rule-based", replans=8)
    assert rec.outcomes == ["win"] * 6
    assert len(rec.replanned) > 0 and rec.replans.shape == (len(rec.replanned), 8)
    assert not rec.visits.any() and not rec.q_values.any()
    # Where it is threatened its rules decide (escape), whatever the seed; where nothing is
    # near, its wander is a random draw among safe moves that fresh agents do not repeat.
    agree = (rec.replans == rec.actions[rec.replanned][:, None]).mean(1)
    quiet = rec.quiet[rec.replanned]
    assert agree.max() == 1.0
    assert agree[quiet].mean() < 1.0
    marginal = entropy(distribution(rec.actions))
    assert distribution(rec.actions)[5] > 0.02  # it lays bombs
    points = offline_imitation(rec, steps=400, lr=1e-3, batch=64, held_out=0.34, points=2)
    assert points[-1].train_loss < marginal - 0.3
