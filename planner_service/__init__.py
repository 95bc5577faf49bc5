"""The shallow MCTS demonstrator: a UCT planner over `env.step`, its service and client.

The rooms: what a search is asked and finds (`settings`), the search itself in Python over
`env.step` (`mcts`) and compiled over the packed kernel (`jit_search`, which `mcts` calls
for the settings it runs), the planner as an agent (`agent`), and the plan service, its
wire format and its client (`service`, `wire`, `client`).

Importing the package only registers the ``mcts`` agent; the planner modules load when an
agent is first made (the import stays cheap for the CLI and the workers)."""
from __future__ import annotations

from env.agents import register_agent


def _mcts_factory(argument, seed):
    from .agent import make_mcts_agent

    return make_mcts_agent(argument, seed)


register_agent("mcts", _mcts_factory)
