"""The action-filter variant in the workers: masked losses by hand, segments that carry the
filter's masks, actors that keep to them, the demonstrator's filtered choice, evaluation."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from env.observe import observe
from env.agents.safety import safe_actions
from workers.config import TrainConfig
from workers.evaluate import evaluate_model
from workers.losses import a3c_loss, masked_logits, safe_action_loss
from workers.model import build_model
from workers.rollout import BatchCollector, Match, network_actor
from workers.update import batch_loss
from workers.actors import filtered_choice
from workers.worker import Worker

torch.set_num_threads(1)


def test_masked_logits_give_forbidden_actions_zero_probability_and_finite_entropy():
    logits = torch.tensor([[1.0, 2.0, 3.0, 0.0, 0.0, 0.5]], requires_grad=True)
    allowed = torch.tensor([[True, False, True, False, False, False]])
    probs = torch.softmax(masked_logits(logits, allowed), 1)
    e1, e3 = math.exp(1.0), math.exp(3.0)
    assert torch.allclose(probs, torch.tensor([[e1 / (e1 + e3), 0, e3 / (e1 + e3), 0, 0, 0]]))
    terms = a3c_loss(masked_logits(logits, allowed), torch.zeros(1), torch.tensor([2]),
                     torch.ones(1))
    assert torch.isfinite(terms.total)
    terms.total.backward()
    # The A3C terms give forbidden actions no gradient.
    assert logits.grad[0, [1, 3, 4, 5]].abs().max() == 0


def test_safe_action_loss_is_minus_log_the_probability_on_allowed_actions():
    logits = torch.tensor([[0.0, 1.0, 2.0, 0.0, 0.0, 0.0], [0.0] * 6])
    allowed = torch.tensor([[True, True, False, False, False, False], [True] * 6])
    p = torch.softmax(logits[0], 0)
    expected = (-torch.log(p[0] + p[1]) + 0.0) / 2  # the second row: all allowed, loss 0
    assert torch.allclose(safe_action_loss(logits, allowed), expected)


def test_collector_with_the_filter_records_the_masks_and_refuses_forbidden_actions():
    matches = [Match("mini", "static", np.random.SeedSequence([5, g])) for g in range(3)]
    collector = BatchCollector(matches, t_max=30, action_filter=True)
    model = build_model(8, seed=0)
    seen = []

    def act(x, games, allowed):
        for g, row in zip(games, allowed):
            m = matches[g]
            np.testing.assert_array_equal(row, safe_actions(observe(m.state, m.learner)))
            seen.append(row.copy())
        return network_actor(model, np.random.default_rng(0))(x, games, allowed)

    segments = collector.collect(act)
    for seg in segments:
        assert seg.allowed.shape == (len(seg), 6)
        assert all(seg.allowed[t, a] for t, a in enumerate(seg.actions))
    assert len(seen) == sum(len(s) for s in segments)

    lone = [Match("mini", "static", 9)]

    def reckless(x, games, allowed):
        # Lay a bomb and then stand on it: a few steps later standing still is forbidden.
        return [5 if lone[g].state.step_count == 0 else 0 for g in games]

    with pytest.raises(ValueError, match="forbids"):
        BatchCollector(lone, t_max=20, action_filter=True).collect(reckless)


def test_batch_loss_with_the_filter_is_the_masked_a3c_loss_plus_the_safety_term():
    config = TrainConfig(action_filter=True, safety_coef=0.7, envs_per_worker=2)
    matches = [Match("mini", "static", np.random.SeedSequence([11, g])) for g in range(2)]
    collector = BatchCollector(matches, t_max=12, action_filter=True)
    model = build_model(8, seed=1)
    segments = collector.collect(network_actor(model, np.random.default_rng(2)))
    total, stats = batch_loss(model, segments, config, "a3c", 800.0)
    # By hand, on the same frames.
    x = torch.cat([torch.from_numpy(np.ascontiguousarray(s.features)) for s in segments])
    out = model(x)
    critic = lambda planes: float(model(torch.from_numpy(np.ascontiguousarray(planes))[None]  # noqa: E731
                                        ).value[0].detach())
    from workers.losses import n_step_returns
    boot = [0.0 if s.done else critic(s.next_features) for s in segments]
    returns = torch.from_numpy(np.concatenate(
        [n_step_returns(s.rewards, b, config.gamma) for s, b in zip(segments, boot)]))
    allowed = torch.from_numpy(np.concatenate([s.allowed for s in segments]))
    actions = torch.from_numpy(np.concatenate([s.actions for s in segments]))
    terms = a3c_loss(masked_logits(out.logits, allowed), out.value, actions, returns)
    expected = terms.total + 0.7 * safe_action_loss(out.logits, allowed)
    assert torch.allclose(total, expected, atol=1e-6)
    safety = float(safe_action_loss(out.logits, allowed).detach())
    assert stats.safety == pytest.approx(safety, abs=1e-6)


def test_a_filtered_worker_update_has_finite_gradients():
    config = TrainConfig(action_filter=True, safety_coef=1.0, envs_per_worker=2, t_max=10)
    worker = Worker(config, "a3c", "a3c-0", "tcp://127.0.0.1:1", seed=4)
    segments, grads, stats = worker.play_and_learn()
    assert all(s.allowed is not None for s in segments)
    assert np.isfinite(stats.total) and np.isfinite(stats.safety)
    assert torch.isfinite(worker.flat_grads.flat).all()
    assert worker.flat_grads.flat.abs().sum() > 0


def test_the_demonstrator_takes_the_most_visited_allowed_action():
    result = SimpleNamespace(action=5, visits=(10, 3, 7, 7, 0, 20), q_values=(0, 0, .1, .2, 0, 1))
    every = np.ones(6, bool)
    assert filtered_choice(result, every) == 5
    no_bomb = every.copy()
    no_bomb[5] = False
    assert filtered_choice(result, no_bomb) == 0
    only_sides = np.array([False, False, True, True, False, False])
    assert filtered_choice(result, only_sides) == 3  # equal visits: the higher Q


def test_sampled_play_behind_the_filter_never_suicides_against_static():
    model = build_model(8, seed=0)  # untrained: plain sampling dies often, filtered never
    plain = evaluate_model(model, "mini", "static", 6, "sampled", seed=3)
    filtered = evaluate_model(model, "mini", "static", 6, "sampled+filter", seed=3)
    assert filtered.suicides == 0 and filtered.losses == 0
    assert plain.suicides > 0
