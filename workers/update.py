"""From a collected segment to a gradient: forward, n-step returns, the loss of the worker's
role, backward. The worker pushes the result; the server applies it."""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
import torch

from .config import TrainConfig
from .losses import (a3c_loss, masked_logits, n_step_returns, planner_imitation_loss,
                     safe_action_loss, soft_imitation_loss, terminal_prediction_loss,
                     terminal_targets)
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
    safety: float = 0.0
    """The safe-action loss (`losses.safe_action_loss`), 0 when the action filter is off."""
    imitated: float = 0.0
    """A demonstrator's share of frames that were imitated (below 1 only behind an
    imitation gate, `TrainConfig.imitation_gate`); 0 for A3C workers."""


def _filter_terms(logits: torch.Tensor, segments: Sequence[Segment], config: TrainConfig
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """With the action filter on (segments carry their ``allowed`` masks): the masked
    logits the A3C terms are computed on, and ``safety_coef`` x the safe-action loss of the
    unmasked ones. Off: the logits as they are, and zero."""
    if not segments or segments[0].allowed is None:
        return logits, torch.zeros(())
    allowed = torch.from_numpy(np.concatenate([s.allowed for s in segments]))
    safety = safe_action_loss(logits, allowed) if config.safety_coef else torch.zeros(())
    return masked_logits(logits, allowed), safety


def _targets_of(segment: Segment) -> np.ndarray:
    if segment.targets is None:
        raise ValueError("imitation_target 'visits', an imitation_gate and demonstrator_plays "
                         "below 1 need segments with targets (the planner demonstrator's "
                         "visit shares, gated choices, or choices beside the moves played); "
                         "this one has none")
    return segment.targets


def batch_inputs(segments: Sequence[Segment]) -> tuple[torch.Tensor, list[int]]:
    """The learning batch of ``segments``: every frame, segment after segment, then the
    bootstrap states of the open segments; and each segment's bootstrap row (-1 if done).
    (`BatchCollector.rows` gives the same from its buffer in one copy.)"""
    parts = [torch.from_numpy(np.ascontiguousarray(s.features)) for s in segments]
    boot, row = [], sum(len(s) for s in segments)
    for s in segments:
        if s.next_features is None:
            boot.append(-1)
        else:
            parts.append(torch.from_numpy(np.ascontiguousarray(s.next_features))[None])
            boot.append(row)
            row += 1
    return torch.cat(parts), boot


def batch_loss(model: ActorCritic, segments: Sequence[Segment], config: TrainConfig,
               role: str, episode_length_estimate: float,
               inputs: tuple[torch.Tensor, list[int]] | None = None
               ) -> tuple[torch.Tensor, UpdateStats]:
    """The worker's loss over its segments (one per game) in one forward, graph attached,
    not yet backpropagated.

    A3C on the actions taken; a demonstrator's actions are the planner's, and it adds
    ``imitation_coef`` x cross-entropy(planner action, policy) (or the soft cross-entropy to
    the search's visit shares, ``imitation_target`` "visits"; with ``demonstrator_plays``
    below 1 some actions taken are the learner's, and the targets hold the planner's).
    With the TP head on, adds ``terminal_coef`` x the terminal-prediction loss, its labels
    from the true episode length when the segment ended the episode, else from
    ``episode_length_estimate``.

    Each segment keeps its own n-step returns and bootstrap (A3C: every game is its own
    actor); every loss term is then a mean over all the batch's frames, so one update
    weighs each frame alike whatever the number of games. ``inputs`` is `batch_inputs(segments)` when the caller already
    has it (from the collector's buffer)."""
    x, boot = batch_inputs(segments) if inputs is None else inputs
    out = model(x)
    frames = sum(len(s) for s in segments)
    values_detached = out.value.detach()
    returns_np = np.empty(frames, dtype=np.float32)
    row = 0
    for seg, b in zip(segments, boot):
        bootstrap = 0.0 if b < 0 else float(values_detached[b])
        returns_np[row:row + len(seg)] = n_step_returns(seg.rewards, bootstrap, config.gamma)
        row += len(seg)
    returns = torch.from_numpy(returns_np)
    actions = torch.from_numpy(np.concatenate([s.actions for s in segments]))
    logits, values = out.logits[:frames], out.value[:frames]
    logits, safety = _filter_terms(logits, segments, config)
    terms = a3c_loss(logits, values, actions, returns, config.value_coef, config.policy_coef,
                     config.entropy_coef)
    total = terms.total + config.safety_coef * safety
    imitation = torch.zeros(())
    imitated = 0.0
    if role == "demonstrator":
        if config.soft_imitation:
            # Soft targets (visit shares), gated ones (a move that failed the gate has an
            # all-zero row, or one at the gate's floor weight) or choices the learner may
            # not have played: one soft cross-entropy, its mean over every frame.
            targets_np = np.concatenate([_targets_of(s) for s in segments])
            imitation = soft_imitation_loss(logits, torch.from_numpy(targets_np))
            imitated = full_weight_share(targets_np)
        else:
            imitation = planner_imitation_loss(logits, actions)
            imitated = 1.0
        total = total + config.imitation_coef * imitation
    terminal = torch.zeros(())
    if out.terminal is not None:
        targets = np.concatenate([
            terminal_targets(s.first_step, len(s), (s.first_step + len(s)) if s.done
                             else episode_length_estimate) for s in segments])
        terminal = terminal_prediction_loss(out.terminal[:frames], torch.from_numpy(targets))
        total = total + config.terminal_coef * terminal
    stats = UpdateStats(*(float(t.detach()) for t in (total, terms.value, terms.policy,
                                                       terms.entropy, imitation, terminal)),
                        0.0, float(safety.detach()), imitated)
    return total, stats


def compute_batch_gradients(model: ActorCritic, segments: Sequence[Segment],
                            config: TrainConfig, role: str, episode_length_estimate: float,
                            flat: FlatGradients | None = None,
                            inputs: tuple[torch.Tensor, list[int]] | None = None):
    """Backpropagate `batch_loss` on the local network and return its gradients (clipped
    to ``max_grad_norm``) and the update's stats. Without ``flat``: named float32 arrays,
    views of the ``.grad`` tensors that stay valid until the next call. With ``flat`` (a
    `FlatGradients` of this model): the flat vector as a protocol ``Packed``, pushed without
    a packing copy, also valid until the next call."""
    loss, stats = batch_loss(model, segments, config, role, episode_length_estimate, inputs)
    return _backward(model, loss, stats, config, flat)


def compute_replay_gradients(model: ActorCritic, features: np.ndarray, targets: np.ndarray,
                             config: TrainConfig, flat: FlatGradients | None = None,
                             allowed: np.ndarray | None = None):
    """A replayed demonstration update (`workers.replay`): ``imitation_coef`` x the
    cross-entropy between the policy on stored ``features`` and their stored imitation
    ``targets`` ([B, 6]), alone (old frames have no returns under the current policy, so no
    A3C terms), backpropagated and clipped as `compute_batch_gradients`. ``features`` may be
    strided (the replay's channels-last copies: the network takes them as they are). With
    ``allowed`` ([B, 6] bool, the action filter's masks of those frames) the policy is the
    masked one, as in the live update behind the filter."""
    out = model(torch.from_numpy(features))
    logits = out.logits if allowed is None else masked_logits(out.logits,
                                                               torch.from_numpy(allowed))
    imitation = soft_imitation_loss(logits, torch.from_numpy(targets))
    loss = config.imitation_coef * imitation
    stats = UpdateStats(float(loss.detach()), 0.0, 0.0, 0.0, float(imitation.detach()), 0.0,
                        0.0, 0.0, full_weight_share(targets))
    return _backward(model, loss, stats, config, flat)


def full_weight_share(targets: np.ndarray) -> float:
    """The share of imitation ``targets`` rows ([B, 6]) at full weight: every row but those
    an imitation gate dropped (zeros) or kept at its floor's weight (`TrainConfig.
    gate_floor`). The ``imitated`` column of a demonstrator's loss lines."""
    return float((targets.sum(1) > 1.0 - 1e-4).mean()) if len(targets) else 0.0


def _backward(model: ActorCritic, loss: torch.Tensor, stats: UpdateStats,
              config: TrainConfig, flat: FlatGradients | None):
    if flat is None:
        model.zero_grad(set_to_none=True)
    else:
        flat.zero()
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
