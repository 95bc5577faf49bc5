"""A stateful, playground-style wrapper around the pure game (``reset``/``step``/``act``)."""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from .agents.base import Agent
from .agents.joint import joint_action
from .ascii import board_to_text
from .board import new_game
from .config import GameConfig, get_config
from .constants import NUM_ACTIONS
from .observe import observe_all
from .rules import outcome, step
from .state import State


class PommermanEnv:
    """Pommerman with the reference's v0 interface (old gym 4-tuple), over `env.step`.

    ``PommermanEnv(config, agents=None, training_agent=None)``: ``config`` is a name
    (``"mini"``, ``"OneVsOne-v0"``, ``"ffa"``, ``"team"``) or a `GameConfig`; ``agents``,
    when given, are one `Agent` per player, initialised here with their ids, reset at every
    episode, and asked by `act`. ``training_agent``, as in the reference, also ends a
    FFA/OneVsOne episode when that agent dies.

    ## Actions
    One int in 0..5 per agent (Stop, Up, Down, Left, Right, Bomb), passed to `step` as a
    sequence in agent-id order. Dead agents' actions are ignored.

    ## Observation
    A list with one dict per agent (`env.observe.observe`): the reference's keys, dtypes and
    shapes (board uint8 n x n, bomb and flame maps float64, position, ammo, blast_strength,
    can_kick, teammate, enemies, alive, game_type, game_env, step_count). In ``team`` the
    board shows fog (5) outside each agent's 9x9 view.

    ## Rewards
    A list of ints, one per agent, as the reference's v0 env: in FFA/OneVsOne +1 to the last
    one alive and -1 to the others; all -1 when the step limit is reached with several alive;
    otherwise 0 (FFA: -1 for the dead). Team games reward a surviving team +1, the other -1.

    ## Episode end
    ``done`` when the step count reaches the config's ``max_steps`` (800), when at most one
    agent (FFA/OneVsOne) or team (Team) is left, or when ``training_agent`` is dead. ``info``
    has ``result`` (`Result.Win`/`Tie`/`Incomplete`), ``winners`` on a win and ``deaths``
    (agent id -> owners of the bombs that hit it) on a step where someone died. Call `reset`
    again after ``done``.

    Seeding: one ``numpy.random.Generator`` per env. ``reset(seed=k)`` reseeds it, so the same
    seed gives the same board; ``reset()`` draws the next board from the same generator (for
    ``mini``, new corners, walls, wood and power-ups every episode).
    """

    def __init__(self, config: str | GameConfig, agents: Sequence[Agent] | None = None,
                 training_agent: int | None = None) -> None:
        self.config = get_config(config)
        k = self.config.num_agents
        if agents is not None:
            agents = list(agents)
            if len(agents) != k:
                raise ValueError(f"{self.config.name} has {k} agents; {len(agents)} given")
            for i, agent in enumerate(agents):
                agent.init_agent(i, self.config)
        if training_agent is not None and not 0 <= training_agent < k:
            raise ValueError(f"training_agent {training_agent} is not an agent id (0..{k - 1})")
        self.agents = agents
        self.training_agent = training_agent
        self.np_random = np.random.default_rng()
        self._state: State | None = None
        self._done = False

    @property
    def state(self) -> State:
        """The current game state (a value: keeping it is safe, `step` makes a new one)."""
        if self._state is None:
            raise RuntimeError("call reset() before using the env")
        return self._state

    @property
    def done(self) -> bool:
        return self._done

    def reset(self, seed: int | None = None) -> list[dict[str, Any]]:
        """Start a new episode (reseeding the env's generator when ``seed`` is given)."""
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        self._state = new_game(self.config, self.np_random)
        self._done = False
        if self.agents is not None:
            for agent in self.agents:
                agent.reset()
        return self.observations()

    def observations(self) -> list[dict[str, Any]]:
        """Every agent's observation of the current state."""
        return observe_all(self.state)

    def act(self, observations: Sequence[dict[str, Any]]) -> list[int]:
        """Ask every living agent for its action (Stop for the dead). Agents with
        ``wants_state`` also get the true state."""
        if self.agents is None:
            raise RuntimeError("act() needs the env to be built with agents")
        return joint_action(self.state, self.agents, observations)

    def step(self, actions: Sequence[int]) -> tuple[list[dict[str, Any]], list[int], bool, dict]:
        """Play one joint action: ``(observations, rewards, done, info)``."""
        if self._done:
            raise RuntimeError("the episode is over; call reset()")
        state = self.state
        if len(actions) != len(state.agents):
            raise ValueError(f"expected {len(state.agents)} actions, got {len(actions)}")
        for i, a in enumerate(actions):
            if not (isinstance(a, (int, np.integer)) and 0 <= a < NUM_ACTIONS):
                raise ValueError(f"agent {i}: action {a!r} is not an int in 0..5")
        result = step(state, [int(a) for a in actions])
        rewards, done, info = result.rewards, result.done, result.info
        if self.training_agent is not None:
            done, rewards, end_info = outcome(result.state, self.training_agent)
            if "deaths" in info:
                end_info["deaths"] = info["deaths"]
            info = end_info
        self._state = result.state
        self._done = done
        if done and self.agents is not None:
            for i, agent in enumerate(self.agents):
                agent.episode_end(int(rewards[i]))
        return self.observations(), list(rewards), done, info

    def render(self) -> str:
        """The board as text (`env.ascii` legend) and a line per agent."""
        state = self.state
        n = self.config.board_size
        lines = [f"{self.config.name}  step {state.step_count}/{self.config.max_steps}",
                 board_to_text(state.board, n)]
        for a in state.agents:
            r, c = divmod(a.position, n)
            status = "alive" if a.alive else "dead"
            lines.append(f"agent {a.id} ({r},{c}) {status} ammo {a.ammo} "
                         f"strength {a.blast_strength} kick {'yes' if a.can_kick else 'no'}")
        return "\n".join(lines)

    def run_episode(self, seed: int | None = None) -> tuple[list[int], dict]:
        """Play one episode with the env's agents; returns the last rewards and info."""
        obs = self.reset(seed)
        while True:
            obs, rewards, done, info = self.step(self.act(obs))
            if done:
                return rewards, info


__all__ = ["PommermanEnv"]
