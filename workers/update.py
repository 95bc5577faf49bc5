"""From a collected segment to a gradient: forward, n-step returns, the loss of the worker's
role, backward. The worker pushes the result; the server applies it."""
from __future__ import annotations

from typing import NamedTuple

import torch

from .config import TrainConfig
from .losses import (a3c_loss, n_step_returns, planner_imitation_loss,
                     terminal_prediction_loss, terminal_targets)
from .model import ActorCritic, FlatGradients, get_gradients
from .rollout import Segment


class UpdateStats(NamedTuple):
    """Loss terms of one update, as floats (namespaced like ``losses/value`` in metrics)."""

    total: float
    value: float
    policy: float
    entropy: float
    imitation: float
    terminal: float
    grad_norm: float


def segment_loss(model: ActorCritic, segment: Segment, config: TrainConfig, role: str,
                 episode_length_estimate: float) -> tuple[torch.Tensor, UpdateStats]:
    """The worker's loss on one segment (graph attached, not yet backpropagated).

    A3C on the actions taken; a demonstrator's actions are the planner's, and it adds
    ``imitation_coef`` x cross-entropy(planner action, policy). With the TP head on, adds
    ``terminal_coef`` x the terminal-prediction loss, its labels from the true episode
    length when the segment ended the episode, else from ``episode_length_estimate``."""
    x = torch.from_numpy(segment.features)  # [T, 28, n, n]
    if segment.next_features is not None:
        x = torch.cat([x, torch.from_numpy(segment.next_features)[None]])  # [T+1, ...]
    out = model(x)
    T = len(segment)
    bootstrap = 0.0 if segment.done else float(out.value[T].detach())
    returns = torch.from_numpy(n_step_returns(segment.rewards, bootstrap, config.gamma))
    actions = torch.from_numpy(segment.actions)
    logits, values = out.logits[:T], out.value[:T]
    terms = a3c_loss(logits, values, actions, returns, config.value_coef, config.policy_coef,
                     config.entropy_coef)
    total = terms.total
    imitation = torch.zeros(())
    if role == "demonstrator":
        imitation = planner_imitation_loss(logits, actions)
        total = total + config.imitation_coef * imitation
    terminal = torch.zeros(())
    if out.terminal is not None:
        length = (segment.first_step + T) if segment.done else episode_length_estimate
        targets = torch.from_numpy(terminal_targets(segment.first_step, T, length))
        terminal = terminal_prediction_loss(out.terminal[:T], targets)
        total = total + config.terminal_coef * terminal
    stats = UpdateStats(*(float(t.detach()) for t in (total, terms.value, terms.policy,
                                                       terms.entropy, imitation, terminal)),
                        0.0)
    return total, stats


def compute_gradients(model: ActorCritic, segment: Segment, config: TrainConfig, role: str,
                      episode_length_estimate: float, flat: FlatGradients | None = None):
    """Backpropagate the segment's loss on the local network and return its gradients
    (clipped to ``max_grad_norm``) and the update's stats. Without ``flat``: named float32
    arrays, views of the ``.grad`` tensors that stay valid until the next call. With
    ``flat`` (a `FlatGradients` of this model): the flat vector as a protocol ``Packed``,
    pushed without a packing copy, also valid until the next call."""
    if flat is None:
        model.zero_grad(set_to_none=True)
    else:
        flat.zero()
    loss, stats = segment_loss(model, segment, config, role, episode_length_estimate)
    loss.backward()
    if flat is not None and not flat.check():
        flat.gather()
    params = [p for p in model.parameters() if p.grad is not None]
    if config.max_grad_norm is not None:
        norm = torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
    else:
        norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params]))
    # Views, not copies: the next call's zero_grad(set_to_none=True) gives the next backward
    # new tensors, so these stay intact until the caller has pushed them.
    grads = flat.packed() if flat is not None else get_gradients(model, copy=False)
    return grads, stats._replace(grad_norm=float(norm))
