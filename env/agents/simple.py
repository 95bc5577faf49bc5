"""The trivial agents: the paper's Static opponent and the uniform random agent."""
from __future__ import annotations

from ..constants import NUM_ACTIONS, STOP
from .base import Agent


class StaticAgent(Agent):
    """Always Stop: the paper's Static opponent."""

    name = "static"

    def act(self, observation, state=None) -> int:
        return STOP


class RandomAgent(Agent):
    """Uniform over the six actions (the reference's ``RandomAgent``)."""

    name = "random"

    def act(self, observation, state=None) -> int:
        return int(self.rng.integers(NUM_ACTIONS))
