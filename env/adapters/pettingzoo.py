"""The game as a PettingZoo ``ParallelEnv``: every agent of any config acts at once.

Needs the ``pettingzoo`` extra (``pip install 'pi-a3c[pettingzoo]'``); nothing else in the
project imports this module::

    from env.adapters.pettingzoo import PommermanParallelEnv
    e = PommermanParallelEnv()                     # mini, 28 feature planes per agent
    e = PommermanParallelEnv("team", observation="dict", render_mode="rgb_array")
    obs, infos = e.reset(seed=0)
    while e.agents:
        obs, rewards, terminations, truncations, infos = e.step(
            {a: e.action_space(a).sample() for a in e.agents})

`PommermanParallelEnv`'s docstring says what the agents, actions, observations, rewards and
episode ends are; docs/ecosystem.md has the same with examples.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ..board import new_game
from ..compiled.kernel_obs import PlaneEncoder
from ..config import GameConfig
from ..constants import NUM_ACTIONS, STOP, GameType, Result
from ..features import NUM_PLANES, FeatureEncoder, global_planes
from .gym import adapter_config, dict_observation, dict_observation_space
from .pomme_env import PommermanEnv, checked_engine
from ..replays.render import render_rgb, render_text
from ..state import State


def agent_name(agent_id: int) -> str:
    return f"agent_{agent_id}"


class PommermanParallelEnv(ParallelEnv):
    """All agents of one config acting at once, stepped by the compiled kernel.

    ``PommermanParallelEnv(config="mini", observation="planes", render_mode=None,
    cell_px=16, max_steps=None, team_credit=False, engine="kernel")``; constructible with no
    arguments.

    ## Agents
    ``agent_0`` .. ``agent_{k-1}`` (``possible_agents``), the game's agent ids. An agent
    that dies is terminated in that step and is gone from ``agents`` afterwards, as
    PettingZoo expects. With ``team_credit=True``, in team games an agent that dies while
    its teammate lives stays in ``agents`` until its team's result is known, as the
    playground keeps its dead players: its actions are taken as Stop, its reward is 0 until
    then, and it ends with its team's ±1 (so a learner gets credit for a win its teammate
    finished). FFA and 1v1 are the same either way.

    ## Actions
    ``Discrete(6)`` each (Stop, Up, Down, Left, Right, Bomb); a missing action is Stop, an
    action for an agent not in the game is refused.

    ## Observation
    Per agent, from its own seat: ``"planes"`` (default), its 28 feature planes, ``Box(0,
    1, (28, n, n), float32)``; or ``"dict"``, its playground observation as the ``Dict``
    space of `env.adapters.gym.dict_observation_space`. Team games show fog outside each view.

    ## Rewards
    Each agent's game reward of the step: in FFA -1 in the step it dies; in team games 0
    for an agent that dies while its teammate lives (its team's result is not known yet and
    goes to the survivors, or with ``team_credit`` to it as well at the end); ±1 when the
    game is won and lost; -1 for everyone at the step limit.

    ## Episode end
    When the game is decided every agent still in it is terminated; when the step limit
    ends it undecided they are truncated. ``infos`` then carry ``result`` and ``winners``.

    ## Seeding
    ``reset(seed=k)`` fixes the board (and so the whole game, given the actions);
    ``reset()`` draws the next board from the same generator.

    ## Global state (centralised critics, MAPPO)
    ``state()`` is the whole game as 28 planes, ``state_space`` ``Box(0, 1, (28, n, n),
    float32)``: `env.features.global_planes`, the observation planes' layout seen by no one
    (no fog, agents by id, every agent's true abilities).

    ## Render
    ``render_mode="rgb_array"`` (`env.replays.render.render_rgb`) or ``"ansi"`` (text).

    ## Engine
    ``engine="kernel"`` (the default) steps the packed state with the compiled kernel and
    encodes every agent's planes from it (`env.compiled.kernel_obs.PlaneEncoder`); a `State`
    is unpacked only for ``state()``, ``game_state`` and `render`. ``engine="reference"``
    steps the readable `env.rules.step`. Both play the same games step for step
    (`tests/test_pettingzoo_env.py`).
    """

    metadata = {"name": "pommerman_v0", "render_modes": ["rgb_array", "ansi"],
                "render_fps": 8, "is_parallelizable": True}

    def __init__(self, config: str | GameConfig = "mini", observation: str = "planes",
                 render_mode: str | None = None, cell_px: int = 16,
                 max_steps: int | None = None, team_credit: bool = False,
                 engine: str = "kernel") -> None:
        cfg = adapter_config(config, max_steps, observation, render_mode,
                             self.metadata["render_modes"])
        self.config = cfg
        self.engine = checked_engine(engine)
        self.team_credit = bool(team_credit)
        self.observation = observation
        self.render_mode = render_mode
        self.cell_px = cell_px
        self.possible_agents = [agent_name(i) for i in range(cfg.num_agents)]
        self.agents: list[str] = []
        self._ids = {name: i for i, name in enumerate(self.possible_agents)}
        n = cfg.board_size
        if observation == "planes":
            obs_space = lambda: spaces.Box(0.0, 1.0, (NUM_PLANES, n, n), np.float32)  # noqa: E731
        else:
            obs_space = lambda: dict_observation_space(cfg)  # noqa: E731
        self._observation_spaces = {a: obs_space() for a in self.possible_agents}
        self._action_spaces = {a: spaces.Discrete(NUM_ACTIONS) for a in self.possible_agents}
        self.state_space = spaces.Box(0.0, 1.0, (NUM_PLANES, n, n), np.float32)
        self._rng = np.random.default_rng()
        self._encoders: dict[str, FeatureEncoder | PlaneEncoder] = {}
        self._game = PommermanEnv(cfg, engine=engine)
        self._started = False
        self._obs: list[dict[str, Any]] | None = None  # every agent's dict, built when asked

    # The test suite wants the very same space object on every call (so seeding sticks).
    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    @property
    def game_state(self) -> State:
        """The current game state (with the kernel engine, unpacked when asked for)."""
        if not self._started:
            raise RuntimeError("call reset() before using the env")
        return self._game.state

    def state(self) -> np.ndarray:
        """The global state of the current position (see the class docstring)."""
        return global_planes(self.game_state)

    def _observe(self, agent: str) -> Any:
        i = self._ids[agent]
        if self.observation == "planes" and self.engine == "kernel":
            return self._game.planes(self._encoders[agent])
        if self._obs is None:
            self._obs = self._game.observations()
        if self.observation == "planes":
            return self._encoders[agent].encode(self._obs[i])
        return dict_observation(self._obs[i], self.config)

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._obs = self._game.start(new_game(self.config, self._rng))
        self._started = True
        self.agents = list(self.possible_agents)
        encoder = PlaneEncoder if self.engine == "kernel" else FeatureEncoder
        self._encoders = {a: encoder(self.config, self._ids[a]) for a in self.agents}
        return {a: self._observe(a) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("every agent is done; call reset()")
        unknown = sorted(set(actions) - set(self.agents))
        if unknown:
            raise ValueError(f"actions for agents not in the game: {unknown}")
        joint = [STOP] * self.config.num_agents
        game = self._game
        alive = set(game.alive_ids())
        for agent in self.agents:
            action = actions.get(agent, STOP)
            if not (type(action) is int and 0 <= action < NUM_ACTIONS) and \
                    not self._action_spaces[agent].contains(action):
                raise ValueError(f"{agent}: action {action!r} is not in Discrete(6)")
            if self._ids[agent] in alive:  # a waiting dead one: Stop
                joint[self._ids[agent]] = int(action)
        self._obs = None
        game_rewards, done, info = game.advance(joint)
        alive = set(game.alive_ids())
        acting = self.agents
        over_time = game.step_count >= self.config.max_steps
        # Out of time with several agents (teams) left: a tie by the clock, not decided.
        decided = done and not (over_time and info["result"] == Result.Tie and len(alive) > 1)
        rewards, terminations, truncations, infos = {}, {}, {}, {}
        for agent in acting:
            i = self._ids[agent]
            rewards[agent] = float(game_rewards[i])
            dead = i not in alive
            waits = dead and self.team_credit and self._teammate_alive(alive, i)
            terminations[agent] = (dead and not waits) or decided
            truncations[agent] = done and not terminations[agent]
            infos[agent] = {}
            if done:
                infos[agent]["result"] = info["result"].name
                if "winners" in info:
                    infos[agent]["winners"] = [agent_name(w) for w in info["winners"]]
        observations = {a: self._observe(a) for a in acting}
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        return observations, rewards, terminations, truncations, infos

    def _teammate_alive(self, alive: set[int], agent_id: int) -> bool:
        """Whether ``agent_id`` has a teammate among ``alive`` (never outside team games)."""
        if self.config.game_type != GameType.Team:
            return False
        team = self.config.team_of(agent_id)
        return any(j in alive for j in team if j != agent_id)

    def render(self):
        if self.render_mode == "rgb_array":
            return render_rgb(self.game_state, self.cell_px)
        if self.render_mode == "ansi":
            return render_text(self.game_state)
        return None

    def close(self) -> None:
        pass


def parallel_env(**kwargs: Any) -> PommermanParallelEnv:
    """The parallel env, by PettingZoo's usual factory name (``parallel_env(config="team")``)."""
    return PommermanParallelEnv(**kwargs)


def env(**kwargs: Any):
    """The same game as a PettingZoo ``AECEnv`` (agents act in turn, one ``step`` each),
    by PettingZoo's usual factory name: `parallel_env` converted with PettingZoo's own
    ``parallel_to_aec`` (its order-enforcing wrapper included)."""
    from pettingzoo.utils.conversions import parallel_to_aec

    return parallel_to_aec(PommermanParallelEnv(**kwargs))


__all__ = ["PommermanParallelEnv", "agent_name", "env", "parallel_env"]
