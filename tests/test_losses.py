"""Returns and losses against values and gradients worked out by hand in numpy."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from workers.losses import (a3c_loss, masked_logits, n_step_returns, planner_imitation_loss,
                            soft_imitation_loss, terminal_prediction_loss, terminal_targets)


def _softmax(z: np.ndarray) -> np.ndarray:
    e = np.exp(z - z.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def test_n_step_returns_by_hand():
    # R_2 = 1 + 0.5*4 = 3; R_1 = 0 + 0.5*3 = 1.5; R_0 = 2 + 0.5*1.5 = 2.75
    out = n_step_returns(np.array([2.0, 0.0, 1.0]), bootstrap=4.0, gamma=0.5)
    np.testing.assert_allclose(out, [2.75, 1.5, 3.0])
    assert out.dtype == np.float32


def test_n_step_returns_terminal_and_paper_gamma():
    # Sparse reward: a win on the last of 20 steps with gamma 0.999 and no bootstrap.
    rewards = np.zeros(20)
    rewards[-1] = 1.0
    out = n_step_returns(rewards, bootstrap=0.0, gamma=0.999)
    np.testing.assert_allclose(out, 0.999 ** np.arange(19, -1, -1), rtol=1e-6)


def test_n_step_returns_rejects_2d():
    with pytest.raises(ValueError):
        n_step_returns(np.zeros((2, 2)), 0.0, 0.9)


def test_terminal_targets():
    np.testing.assert_allclose(terminal_targets(0, 4, 4), [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(terminal_targets(2, 2, 5), [0.6, 0.8])
    # An estimate that falls short is clipped to 1.
    np.testing.assert_allclose(terminal_targets(3, 2, 4), [1.0, 1.0])
    with pytest.raises(ValueError):
        terminal_targets(0, 1, 0)


def _a3c_case():
    logits = np.array([[0.1, -0.2, 0.3, 0.0, 0.5, -1.0],
                       [1.0, 0.0, -0.5, 0.2, 0.1, 0.3],
                       [-0.3, 0.4, 0.0, 0.9, -0.1, 0.2]])
    values = np.array([0.2, -0.1, 0.5])
    actions = np.array([4, 0, 3])
    returns = np.array([1.0, 0.3, -0.5])
    return logits, values, actions, returns


def test_a3c_loss_values_and_gradients_by_hand():
    logits, values, actions, returns = _a3c_case()
    T = len(actions)
    z = torch.tensor(logits, requires_grad=True)
    v = torch.tensor(values, requires_grad=True)
    terms = a3c_loss(z, v, torch.tensor(actions), torch.tensor(returns))
    terms.total.backward()

    p = _softmax(logits)
    adv = returns - values
    onehot = np.eye(6)[actions]
    log_p = np.log(p)
    value = np.mean(adv ** 2)
    policy = -np.mean(log_p[np.arange(T), actions] * adv)
    H = -(p * log_p).sum(1)
    assert terms.value.item() == pytest.approx(value)
    assert terms.policy.item() == pytest.approx(policy)
    assert terms.entropy.item() == pytest.approx(H.mean())
    assert terms.total.item() == pytest.approx(0.5 * value + policy - 0.01 * H.mean())

    # d/dV of 0.5*mean((R-V)^2) = -(R-V)/T; the policy term does not reach V.
    np.testing.assert_allclose(v.grad.numpy(), -adv / T, rtol=1e-6)
    # d(-log p_a * A)/dz = (p - onehot) * A; dH/dz_j = -p_j (log p_j + H).
    d_policy = (p - onehot) * adv[:, None] / T
    d_entropy = -p * (log_p + H[:, None]) / T
    np.testing.assert_allclose(z.grad.numpy(), d_policy - 0.01 * d_entropy, rtol=1e-6,
                               atol=1e-12)


def test_a3c_loss_coefficients():
    logits, values, actions, returns = _a3c_case()
    args = (torch.tensor(logits), torch.tensor(values), torch.tensor(actions),
            torch.tensor(returns))
    base = a3c_loss(*args)
    only_value = a3c_loss(*args, value_coef=1.0, policy_coef=0.0, entropy_coef=0.0)
    assert only_value.total.item() == pytest.approx(base.value.item())


def test_planner_imitation_loss_by_hand():
    logits, _, actions, _ = _a3c_case()
    T = len(actions)
    z = torch.tensor(logits, requires_grad=True)
    loss = planner_imitation_loss(z, torch.tensor(actions))
    loss.backward()
    p = _softmax(logits)
    assert loss.item() == pytest.approx(-np.mean(np.log(p[np.arange(T), actions])))
    np.testing.assert_allclose(z.grad.numpy(), (p - np.eye(6)[actions]) / T, rtol=1e-6,
                               atol=1e-12)


def test_soft_imitation_loss_by_hand_and_one_hot_is_the_papers():
    logits, _, actions, _ = _a3c_case()
    T = len(actions)
    rng = np.random.default_rng(3)
    targets = rng.dirichlet(np.ones(6), size=T).astype(np.float32)
    z = torch.tensor(logits, requires_grad=True)
    loss = soft_imitation_loss(z, torch.from_numpy(targets))
    loss.backward()
    p = _softmax(logits)
    assert loss.item() == pytest.approx(-np.mean((targets * np.log(p)).sum(1)), rel=1e-5)
    # The gradient of a cross-entropy with a distribution: (softmax - target) / T.
    np.testing.assert_allclose(z.grad.numpy(), (p - targets) / T, rtol=1e-5, atol=1e-8)
    one_hot = torch.from_numpy(np.eye(6, dtype=np.float32)[actions])
    z2 = torch.tensor(logits)
    assert soft_imitation_loss(z2, one_hot).item() == pytest.approx(
        planner_imitation_loss(z2, torch.tensor(actions)).item(), rel=1e-6)
    # A target of 0 on a masked action adds nothing (no NaN from 0 x its log-probability).
    masked = masked_logits(z2, torch.from_numpy(targets > 0.1))
    value = soft_imitation_loss(masked, torch.from_numpy(np.where(targets > 0.1, targets, 0)))
    assert torch.isfinite(value)


def test_terminal_prediction_loss_by_hand():
    pred = torch.tensor([0.2, 0.5, 0.9], requires_grad=True)
    target = torch.tensor([0.25, 0.5, 0.75])
    loss = terminal_prediction_loss(pred, target)
    loss.backward()
    assert loss.item() == pytest.approx((0.05 ** 2 + 0 + 0.15 ** 2) / 3)
    np.testing.assert_allclose(pred.grad.numpy(), 2 * np.array([-0.05, 0.0, 0.15]) / 3,
                               rtol=1e-5, atol=1e-7)
