"""Returns and losses of A3C, planner imitation (PI-A3C) and terminal prediction (A3C-TP).

Tiny pure functions: numpy for the returns (no gradient flows through them), torch for the
losses. Every term is a mean over the T steps of one rollout segment, so its scale does not
depend on t_max (the paper's planner-imitation loss is written with the same 1/N).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F


def n_step_returns(rewards: np.ndarray, bootstrap: float, gamma: float) -> np.ndarray:
    """``R_t = r_t + gamma * R_{t+1}`` with ``R_T = bootstrap`` for a segment of T steps.

    ``rewards`` [T]; ``bootstrap`` is 0 when the segment ended the episode, else the critic's
    value of the state after the last step. Returns [T] float32."""
    rewards = np.asarray(rewards, dtype=np.float64)
    if rewards.ndim != 1:
        raise ValueError(f"rewards must be 1-D, got shape {rewards.shape}")
    out = np.empty(rewards.shape[0], dtype=np.float64)
    running = float(bootstrap)
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = rewards[t] + gamma * running
        out[t] = running
    return out.astype(np.float32)


def terminal_targets(first_step: int, length: int, episode_length: float) -> np.ndarray:
    """A3C-TP labels: the fraction of the episode elapsed, ``(k + 1) / N`` for the state seen
    at step count k, so the state whose action ends the episode gets 1. ``episode_length`` N
    is exact when the segment ended the episode, else an estimate (the caller's choice);
    labels are clipped to 1 when the estimate falls short. Returns [length] float32."""
    if episode_length <= 0:
        raise ValueError(f"episode_length must be positive, got {episode_length}")
    k = np.arange(first_step, first_step + length, dtype=np.float64)
    return np.minimum((k + 1.0) / float(episode_length), 1.0).astype(np.float32)


class A3CTerms(NamedTuple):
    total: torch.Tensor
    """``value_coef * value + policy_coef * policy - entropy_coef * entropy``."""
    value: torch.Tensor
    """``mean_t (R_t - V_t)^2``."""
    policy: torch.Tensor
    """``-mean_t log pi(a_t|s_t) * A_t`` with the advantage ``A_t = R_t - V_t`` held constant."""
    entropy: torch.Tensor
    """``mean_t H(pi(.|s_t))``."""


def a3c_loss(logits: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
             returns: torch.Tensor, value_coef: float = 0.5, policy_coef: float = 1.0,
             entropy_coef: float = 0.01) -> A3CTerms:
    """The A3C loss of the paper (section 3): logits [T, 6], values [T], actions [T] int64,
    returns [T]. The advantage is detached, so the policy term does not move the critic."""
    log_probs = F.log_softmax(logits, dim=1)  # [T, 6]
    chosen = log_probs.gather(1, actions.view(-1, 1)).squeeze(1)  # [T]
    advantages = (returns - values).detach()
    value = (returns - values).pow(2).mean()
    policy = -(chosen * advantages).mean()
    entropy = -(log_probs.exp() * log_probs).sum(1).mean()
    total = value_coef * value + policy_coef * policy - entropy_coef * entropy
    return A3CTerms(total, value, policy, entropy)


def planner_imitation_loss(logits: torch.Tensor, planner_actions: torch.Tensor) -> torch.Tensor:
    """``L_PI = -1/N sum_i log pi(a_planner_i | s_i)``: cross-entropy between the planner's
    one-hot action and the policy head. logits [T, 6], planner_actions [T] int64."""
    return F.cross_entropy(logits, planner_actions)


def visit_share_targets(visits: np.ndarray, actions: np.ndarray,
                        allowed: np.ndarray | None = None) -> np.ndarray:
    """[B, 6] float32: each search's visit counts ([B, 6]) as shares, the soft target of
    `soft_imitation_loss`, restricted to the ``allowed`` actions ([B, 6] bool) when the
    action filter is on. A row with no visits left (none allowed, no simulation, or an
    agent that does not search) is the one-hot of its action taken (``actions`` [B])."""
    visits = np.asarray(visits, dtype=np.float32).reshape(-1, 6)
    if allowed is not None:
        visits = visits * allowed
    totals = visits.sum(axis=1, keepdims=True)
    shares = np.divide(visits, totals, out=np.zeros_like(visits), where=totals > 0)
    empty = totals[:, 0] <= 0
    shares[empty, np.asarray(actions, dtype=np.int64)[empty]] = 1.0
    return shares


def soft_imitation_loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """``-1/N sum_i sum_a p_i(a) log pi(a | s_i)``: cross-entropy between a soft target (the
    search's visit shares, each row summing to 1) and the policy head; with one-hot
    targets it is `planner_imitation_loss`. Its floor is the targets' mean entropy, not 0.
    logits [T, 6], targets [T, 6] float32. Actions the target gives 0 add nothing, also
    where the action filter masked their logits (`MASKED_LOGIT` is finite, so 0 x its
    log-probability is 0)."""
    return -(targets * F.log_softmax(logits, dim=1)).sum(1).mean()


def terminal_prediction_loss(predicted: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """A3C-TP: ``mean_t (predicted_t - target_t)^2``; both [T], targets from `terminal_targets`."""
    return (predicted - targets).pow(2).mean()


# A large negative logit rather than -inf: softmax gives such an action exactly 0 in float32,
# and 0 * log-prob stays finite in the entropy (0 * -inf would be NaN).
MASKED_LOGIT = -1e9


def masked_logits(logits: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """The policy restricted to the ``allowed`` actions (bool, same shape as ``logits``):
    the distribution the action filter samples from, and the one its A3C terms are
    computed on (invalid-action masking: a forbidden action gets no gradient from them)."""
    return logits.masked_fill(~allowed, MASKED_LOGIT)


def safe_action_loss(logits: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """``-mean_t log sum_{a allowed} pi(a|s_t)`` on the unmasked policy: the probability the
    network itself puts on actions the filter allows. Zero in states where every action is
    allowed; it teaches the network what the filter knows, so that it can act without it."""
    log_probs = F.log_softmax(logits, dim=1)
    return -torch.logsumexp(log_probs.masked_fill(~allowed, MASKED_LOGIT), dim=1).mean()
