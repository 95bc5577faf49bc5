"""The planner as a player: ``mcts[:ROLLOUTS[:OPTION...]]`` for ``make_agent``.

Options after the rollout count, each its own ``:``-separated token: ``dN`` rollout depth,
``msX`` time budget per move in ms (replaces the count), ``cX`` UCB constant, ``gX``
discount, ``hotN`` N simulations when a bomb, flame or opponent is near (``MCTSConfig.
hot_rollouts``; ``rX`` sets how near, in cells), ``random`` or ``rule-based`` rollout policy,
``jit`` or ``python`` search engine (default: the compiled search for random rollouts),
``random-ties`` to break ties among the most visited actions at random.
Examples: ``mcts``, ``mcts:75``, ``mcts:150:d20``, ``mcts:75:rule-based``, ``mcts:ms50``,
``mcts:75:python``, ``mcts:50:hot150``."""
from __future__ import annotations

from dataclasses import replace
from typing import Any


from env.agents.base import Agent
from env.state import State

from .mcts import MCTSConfig, SearchResult, search


def parse_spec(argument: str | None, base: MCTSConfig = MCTSConfig()) -> MCTSConfig:
    """The `MCTSConfig` an agent argument such as ``"150:d20"`` describes."""
    if not argument:
        return base
    changes: dict[str, Any] = {}
    try:
        for token in argument.split(":"):
            if token.isdigit():
                changes["rollouts"] = int(token)
            elif token in ("random", "rule-based"):
                changes["rollout_policy"] = token
            elif token in ("jit", "python"):
                changes["engine"] = token
            elif token == "random-ties":
                changes["tie_break"] = "random"
            elif token.startswith("ms"):
                changes["budget_ms"] = float(token[2:])
            elif token.startswith("hot") and token[3:].isdigit():
                changes["hot_rollouts"] = int(token[3:])
            elif token.startswith("r") and token[1:].isdigit():
                changes["hot_radius"] = int(token[1:])
            elif token.startswith("d") and token[1:].isdigit():
                changes["depth"] = int(token[1:])
            elif token.startswith("c"):
                changes["c"] = float(token[1:])
            elif token.startswith("g"):
                changes["discount"] = float(token[1:])
            else:
                raise ValueError(f"unknown option {token!r}")
        return replace(base, **changes)
    except ValueError as e:
        raise ValueError(f"bad mcts agent spec {argument!r}: {e} (expected e.g. 'mcts:75', "
                         f"'mcts:150:d20', 'mcts:75:rule-based', 'mcts:ms50', "
                         f"'mcts:50:hot150')") from None


class MCTSAgent(Agent):
    """Plans every move with `search` on the true state it is given (``wants_state``)."""

    name = "mcts"
    wants_state = True

    def __init__(self, config: MCTSConfig = MCTSConfig(), seed: int | None = None) -> None:
        super().__init__(seed)
        self.mcts_config = config
        self.last_result: SearchResult | None = None

    def act(self, observation: dict[str, Any], state: State | None = None) -> int:
        if state is None:
            raise ValueError("the mcts agent plans on the game state: call act(obs, state=...)")
        if self.agent_id is None:
            raise ValueError("init_agent(agent_id, config) must be called before act")
        self.last_result = search(state, self.agent_id, self.mcts_config, self.rng)
        self.last_visits = self.last_result.visits
        return self.last_result.action


def make_mcts_agent(argument: str | None, seed: int | None) -> MCTSAgent:
    """Factory registered as ``mcts``."""
    return MCTSAgent(parse_spec(argument), seed)


__all__ = ["MCTSAgent", "make_mcts_agent", "parse_spec"]
