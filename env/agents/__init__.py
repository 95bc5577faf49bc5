"""Agents by name. ``make_agent("mcts:75", seed=1)`` parses ``name[:argument]``.

Packages above the game (the planner, learned policies) add their agents with
`register_agent`, so the game never imports them."""
from __future__ import annotations

from typing import Callable

from .base import Agent, ask
from .joint import joint_action
from .playground import PlaygroundAgent, playground_factory
from .rule_based import RuleBasedAgent, rule_based_factory
from .simple import RandomAgent, SafeRandomAgent, SafeStaticAgent, StaticAgent

AgentFactory = Callable[[str | None, int | None], Agent]
_FACTORIES: dict[str, AgentFactory] = {}


def register_agent(name: str, factory: AgentFactory) -> None:
    """``factory(argument, seed) -> Agent``; ``argument`` is the text after ``:`` or None."""
    _FACTORIES[name] = factory


def agent_names() -> list[str]:
    return sorted(_FACTORIES)


def make_agent(spec: str, seed: int | None = None) -> Agent:
    name, _, argument = spec.partition(":")
    factory = _FACTORIES.get(name)
    if factory is None:
        raise ValueError(f"unknown agent {name!r}; known: {', '.join(agent_names())}")
    return factory(argument or None, seed)


def _no_argument(cls):
    def factory(argument, seed):
        if argument is not None:
            raise ValueError(f"agent {cls.name!r} takes no argument (got {argument!r})")
        return cls(seed)
    return factory


register_agent("static", _no_argument(StaticAgent))
register_agent("random", _no_argument(RandomAgent))
register_agent("safe-random", _no_argument(SafeRandomAgent))
register_agent("safe-static", _no_argument(SafeStaticAgent))
def _compiled_rule_based(argument: str | None, seed: int | None) -> Agent:
    # Imported when first asked for: the compiled twin loads numba, which the agents that
    # do not need it (and `import env`) should not pay for.
    from .compiled_rule_based import compiled_rule_based_factory

    return compiled_rule_based_factory(argument, seed)


register_agent("rule-based", _compiled_rule_based)
register_agent("rule-based-py", rule_based_factory)
register_agent("playground", playground_factory)

__all__ = ["Agent", "joint_action", "PlaygroundAgent", "RandomAgent", "RuleBasedAgent",
           "SafeRandomAgent", "SafeStaticAgent", "StaticAgent", "agent_names", "ask", "make_agent",
           "register_agent"]
