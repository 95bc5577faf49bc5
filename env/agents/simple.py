"""The trivial agents: the paper's Static opponent, the uniform random agent, and the
random agent behind the action filter (the baseline of the filter variant)."""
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


class SafeRandomAgent(Agent):
    """Uniform over the actions the action filter allows (`env.agents.safety`): what a learner
    behind the filter does before it has learned anything."""

    name = "safe-random"

    def act(self, observation, state=None) -> int:
        from .safety import safe_actions  # the filter builds on the rule-based agent's code

        allowed = [a for a, ok in enumerate(safe_actions(observation)) if ok]
        return allowed[int(self.rng.integers(len(allowed)))]
