"""Learning workers: the network, losses, rollouts and the A3C / demonstrator loops.

Importing the package registers the ``policy`` agent (a trained network as a player, see
`workers.policy_agent`) with the game's agent factory; the network and torch load only when
such an agent is made, so the import stays cheap."""
from __future__ import annotations

from env.agents import register_agent


def _policy_factory(argument, seed):
    from .policy_agent import make_policy_agent

    return make_policy_agent(argument, seed)


register_agent("policy", _policy_factory)
