"""The trivial agents: the paper's Static opponent, the uniform random agent, the random
agent behind the action filter (the baseline of the filter variant), and the Static agent
behind it (waiting, and stepping out of known blasts only)."""
from __future__ import annotations

from ..constants import LAY_BOMB, NUM_ACTIONS, STOP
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


class SafeStaticAgent(Agent):
    """Stop where the action filter allows it, else a uniformly random allowed move; never a
    bomb. The policy of waiting and stepping out of the blasts already on the board: what a
    learner that has learned survival and nothing else plays (a reference for the learners
    trained against Rule-based)."""

    name = "safe-static"

    def act(self, observation, state=None) -> int:
        from .safety import safe_actions

        allowed = safe_actions(observation)
        if allowed[STOP]:
            return STOP
        moves = [a for a, ok in enumerate(allowed) if ok and a != LAY_BOMB]
        if not moves:  # only the bomb: nothing is safe and staying lasts longest; stay
            return STOP
        return moves[int(self.rng.integers(len(moves)))]
