"""Learning workers: the network, losses, rollouts and the A3C / demonstrator loops.

The rooms: the learning math (`model`, `losses`, `update`, `evaluate`), the worker process
and what it acts with (`worker`, `actors`, `rollout`, `seeding`, `policy_agent`), and the
run's configuration (`config`). Starting and watching processes is `workers.launch`, one
level up; studies over many runs are the `experiments` package, above that.

Importing the package registers the ``policy`` agent (a trained network as a player, see
`workers.policy_agent`) with the game's agent factory, and the planner's ``mcts`` (by
importing `planner_service`), so that every agent spec is known wherever `workers` is; the
network and torch load only when such an agent is made, so the import stays cheap.
`make_playground_agent` turns a trained run into an agent of the public playground
(`workers.playground_policy`)."""
from __future__ import annotations

import planner_service  # noqa: F401  (registers the planner's agent, mcts)
from env.agents import register_agent


def _policy_factory(argument, seed):
    from .policy_agent import make_policy_agent

    return make_policy_agent(argument, seed)


register_agent("policy", _policy_factory)


def make_playground_agent(run_dir, mode: str = "greedy", seed: int | None = None):
    """A trained policy as an agent of the public playground (``pommerman.make(...,
    [agent, ...])``): `workers.playground_policy.make_playground_agent`."""
    from .playground_policy import make_playground_agent as make

    return make(run_dir, mode, seed)
