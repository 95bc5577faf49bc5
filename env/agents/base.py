"""The agent interface shared by every player of the game (scripted, learned or planning)."""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ..config import GameConfig
    from ..state import State


class Agent(ABC):
    """``act(observation) -> action`` in 0..5, ``reset()`` between episodes.

    Each agent owns a seeded ``numpy.random.Generator`` so that games replay exactly.
    ``init_agent(agent_id, config)`` tells it which player it is (as the reference's
    ``init_agent``). Agents that plan on the true game state (the MCTS demonstrator, as in
    the paper) set ``wants_state = True`` and then receive ``state=`` in `act`."""

    name = "agent"
    wants_state = False
    last_visits: tuple[int, ...] | None = None
    """Agents that search set this after each `act` to their visit count per action (0..5)
    of that decision; a replay recorded with ``visits=True`` keeps them for the viewer."""

    def __init__(self, seed: int | None = None) -> None:
        self._seed = seed
        self.rng = np.random.default_rng(seed)
        self.agent_id: int | None = None
        self.config: GameConfig | None = None

    def init_agent(self, agent_id: int, config: GameConfig) -> None:
        self.agent_id = agent_id
        self.config = config

    def reset(self) -> None:
        """Forget per-episode memory. The RNG is not reseeded, so successive episodes differ."""

    def episode_end(self, reward: int) -> None:
        """Called once when a game ends with this agent's final reward (the playground's
        ``episode_end``). Nothing to do for most agents."""

    def shutdown(self) -> None:
        """Called once when whoever built this agent is done with it (the playground's
        ``shutdown``, which its env calls on ``close``): release what it holds. Nothing to
        do for most agents."""

    @abstractmethod
    def act(self, observation: dict[str, Any], state: State | None = None) -> int:
        """The action (0..5) for this observation."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(seed={self._seed})"


def ask(agent: Agent, observation: dict[str, Any], state: State | None = None) -> int:
    """``agent``'s raw choice for ``observation``, with ``state=`` only for an agent that
    ``wants_state`` (the rest keep the reference's one-argument ``act``). Callers that take
    answers from outside check them (`joint_action` does)."""
    return agent.act(observation, state=state) if agent.wants_state else agent.act(observation)
