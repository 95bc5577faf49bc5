"""The shallow MCTS demonstrator: a UCT planner over `env.step`, its service and client.

Importing the package only registers the ``mcts`` agent; the planner modules load when an
agent is first made (the import stays cheap for the CLI and the workers)."""
from __future__ import annotations

from env.agents import register_agent


def _mcts_factory(argument, seed):
    from .agent import make_mcts_agent

    return make_mcts_agent(argument, seed)


register_agent("mcts", _mcts_factory)
