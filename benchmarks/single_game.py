"""The single-game worker loop from before batched games, kept as the baseline that
`bench_workers.py` compares the batched collector to, and as an independent reference the
tests check `workers.rollout.BatchCollector` against (same boards, seats and sampled
actions must give the same segments).

``collect(match, choose, t_max)`` plays one `workers.rollout.Match` with a chooser
``choose(features [28, n, n], state, agent_id) -> action``; `network_chooser` is that
chooser for the actor head. The product runs only the batched path
(`BatchCollector`, `workers.rollout.network_actor`, `workers.update.batch_loss`)."""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from env.agents.safety import safe_actions
from env.observe import observe
from env.state import State
from workers.losses import masked_logits
from workers.rollout import Match, Segment

Chooser = Callable[[np.ndarray, State, int], int]


def collect(match: Match, choose: Chooser, t_max: int) -> Segment:
    """Play up to ``t_max`` steps of ``match`` (fewer when the episode ends) with ``choose``:
    one segment, as `BatchCollector` cuts them."""
    feats, actions, rewards, episodes = [], [], [], []
    first_step = match.state.step_count
    done = False
    for _ in range(t_max):
        x = match.features()
        a = int(choose(x, match.state, match.learner))
        r, report = match.advance(a)
        feats.append(x)
        actions.append(a)
        rewards.append(r)
        if report is not None:
            episodes.append(report)
            done = True
            break
    return Segment(
        features=np.stack(feats),
        actions=np.asarray(actions, dtype=np.int64),
        rewards=np.asarray(rewards, dtype=np.float32),
        first_step=first_step,
        done=done,
        next_features=None if done else match.features(),
        episodes=episodes,
    )


def network_chooser(model: torch.nn.Module, rng: np.random.Generator, greedy: bool = False,
                    action_filter: bool = False) -> Chooser:
    """Act with the actor head: sample from its probabilities, or take the most likely;
    with ``action_filter``, among the actions `env.agents.safety` allows only."""
    def choose(features: np.ndarray, state: State, agent_id: int) -> int:
        with torch.no_grad():
            logits = model(torch.from_numpy(features)[None]).logits[0]
        if action_filter:
            allowed = torch.from_numpy(safe_actions(observe(state, agent_id)))
            logits = masked_logits(logits, allowed)
        if greedy:
            return int(torch.argmax(logits))
        probs = torch.softmax(logits.double(), 0).numpy()
        return int(rng.choice(len(probs), p=probs / probs.sum()))
    return choose


__all__ = ["Chooser", "collect", "network_chooser"]
