"""Playing the game for learning: one learner against scripted opponents, cut into segments
of at most t_max steps (the unit of one A3C update), and the per-episode reports.

The acting policy is a function ``choose(features, state, agent_id) -> action`` so the same
collection serves the A3C workers (sample from the network), the demonstrators (ask the
planner) and evaluation (greedy or sampled network).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from env import Result, get_config, new_game, step
from env.agents import make_agent
from env.features import FeatureEncoder
from env.observe import observe
from env.state import State

Chooser = Callable[[np.ndarray, State, int], int]


@dataclass
class Segment:
    """Up to t_max consecutive steps of one episode, seen by the learner."""

    features: np.ndarray
    """[T, 28, n, n] float32: the learner's planes before each action."""
    actions: np.ndarray
    """[T] int64: the actions taken (the planner's, for a demonstrator)."""
    rewards: np.ndarray
    """[T] float32: the learner's reward after each step (the game's sparse rewards)."""
    first_step: int
    """Step count of the game at the segment's first state."""
    done: bool
    """Whether the segment ended the learner's episode (no bootstrap then)."""
    next_features: np.ndarray | None
    """[28, n, n] planes of the state after the last step when not done (for the bootstrap)."""
    episodes: list[dict[str, Any]] = field(default_factory=list)
    """Reports of the episode this segment finished (at most one)."""

    def __len__(self) -> int:
        return len(self.actions)


def episode_report(reward: float, length: int, result: str, suicide: bool) -> dict[str, Any]:
    """The server's episode-stats record; one env frame per learner step."""
    return {"reward": float(reward), "length": int(length), "result": result,
            "suicide": bool(suicide), "frames": int(length)}


class Match:
    """The learner against ``opponent`` agents, one episode after another.

    The learner's seat is drawn each episode (on ``mini`` the corners are drawn too), so it
    learns to play either agent id. Its episode ends when the game ends or when it dies."""

    def __init__(self, game: str, opponent: str, seed: int) -> None:
        self.config = get_config(game)
        self.rng = np.random.default_rng(seed)
        n_agents = self.config.num_agents
        self.opponents = [make_agent(opponent, seed=seed * 16 + i + 1) for i in range(n_agents)]
        self.encoders = [FeatureEncoder(self.config, i) for i in range(n_agents)]
        self.episodes = 0
        self._new_episode()

    def _new_episode(self) -> None:
        self.state = new_game(self.config, int(self.rng.integers(2**31)))
        self.learner = int(self.rng.integers(self.config.num_agents))
        for i, agent in enumerate(self.opponents):
            agent.init_agent(i, self.config)
            agent.reset()
        self.encoders[self.learner].reset()
        self.reward = 0.0

    def features(self) -> np.ndarray:
        """The learner's planes of the current state, [28, n, n] float32."""
        return self.encoders[self.learner].encode(observe(self.state, self.learner))

    def advance(self, action: int) -> tuple[float, dict[str, Any] | None]:
        """Play ``action`` for the learner; the opponents act on their own observations.
        Returns the learner's reward and, when its episode ended, its report (the next
        episode has then begun)."""
        actions = [0] * self.config.num_agents
        for agent in self.state.agents:
            if agent.id == self.learner or not agent.alive:
                continue
            opp = self.opponents[agent.id]
            obs = observe(self.state, agent.id)
            actions[agent.id] = int(opp.act(obs, self.state) if opp.wants_state else opp.act(obs))
        actions[self.learner] = int(action)
        result = step(self.state, actions)
        self.state = result.state
        reward = float(result.rewards[self.learner])
        self.reward += reward
        me = self.state.agents[self.learner]
        if not (result.done or not me.alive):
            return reward, None
        info = result.info
        if info.get("result") == Result.Win and self.learner in info.get("winners", []):
            outcome = "win"
        elif info.get("result") == Result.Tie:
            outcome = "tie"
        else:
            outcome = "loss"
        suicide = self.learner in info.get("deaths", {}).get(self.learner, [])
        report = episode_report(self.reward, self.state.step_count, outcome, suicide)
        self.episodes += 1
        self._new_episode()
        return reward, report


def collect(match: Match, choose: Chooser, t_max: int) -> Segment:
    """Play up to ``t_max`` steps (fewer when the episode ends) with ``choose``."""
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


def network_chooser(model: torch.nn.Module, rng: np.random.Generator, greedy: bool = False
                    ) -> Chooser:
    """Act with the actor head: sample from its probabilities, or take the most likely."""
    def choose(features: np.ndarray, state: State, agent_id: int) -> int:
        with torch.no_grad():
            logits = model(torch.from_numpy(features)[None]).logits[0]
        if greedy:
            return int(torch.argmax(logits))
        probs = torch.softmax(logits.double(), 0).numpy()
        return int(rng.choice(len(probs), p=probs / probs.sum()))
    return choose


def policy_probabilities(model: torch.nn.Module) -> Callable[[np.ndarray], np.ndarray]:
    """``features [B, 28, n, n] -> probs [B, 6]`` of the actor head, for MCTS rollouts with
    the network (PI-A3C-NN)."""
    def probs(features: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32))
            return torch.softmax(model(x).logits, 1).numpy()
    return probs
