"""The game as a Gymnasium environment: one learner against chosen opponents.

Needs the ``gym`` extra (``pip install 'pi-a3c[gym]'``); nothing else in the project
imports this module. Importing it registers ``pi-a3c/Pommerman-v0``::

    import gymnasium, env.adapters.gym
    e = gymnasium.make("pi-a3c/Pommerman-v0", config="mini", opponent="rule-based",
                       observation="planes", render_mode="rgb_array")
    obs, info = e.reset(seed=0)
    obs, reward, terminated, truncated, info = e.step(e.action_space.sample())

(``gymnasium.make("env.adapters.gym:pi-a3c/Pommerman-v0", ...)`` imports the module itself.)
`PommermanGymEnv`'s docstring says what the actions, observations, rewards and episode ends
are; docs/ecosystem.md has the same with examples.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import gymnasium
import numpy as np
from gymnasium import spaces

from ..agents import Agent, StaticAgent, ask, make_agent
from ..agents.compiled_rule_based import CompiledRuleBasedAgent
from ..board import new_game
from ..compiled.kernel_obs import PlaneEncoder
from ..config import GameConfig, get_config
from ..constants import AGENT0, AGENT_DUMMY, DEFAULT_BOMB_LIFE, MAX_AMMO, NUM_ACTIONS, STOP, \
    GameType, Result
from ..features import NUM_PLANES, FeatureEncoder
from ..replays.render import render_rgb, render_text
from ..state import State
from .pomme_env import PommermanEnv, checked_engine

ENV_ID = "pi-a3c/Pommerman-v0"
OBSERVATIONS = ("planes", "dict")


def adapter_config(config: str | GameConfig, max_steps: int | None, observation: str,
                   render_mode: str | None, render_modes: Sequence[str]) -> GameConfig:
    """The game config of an adapter (this one, `env.adapters.pettingzoo`'s), its arguments checked:
    ``max_steps`` (None keeps the config's) shortens or lengthens the game."""
    cfg = get_config(config)
    if max_steps is not None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be positive, got {max_steps}")
        cfg = dataclasses.replace(cfg, max_steps=max_steps)
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {OBSERVATIONS}, got {observation!r}")
    if render_mode is not None and render_mode not in render_modes:
        raise ValueError(f"render_mode must be one of {list(render_modes)} or None, got "
                         f"{render_mode!r}")
    return cfg
MAX_ENEMIES = 3
_ITEM_CODES = AGENT0 + 4  # board codes 0..13


def dict_observation_space(config: GameConfig) -> spaces.Dict:
    """The ``Dict`` space of `dict_observation` for ``config``."""
    n = config.board_size
    k = config.num_agents
    grid = (n, n)
    return spaces.Dict({
        "alive": spaces.MultiBinary(k),
        "board": spaces.Box(0, _ITEM_CODES - 1, grid, np.uint8),
        "bomb_blast_strength": spaces.Box(0.0, float(config.blast_cap), grid, np.float64),
        "bomb_life": spaces.Box(0.0, float(DEFAULT_BOMB_LIFE), grid, np.float64),
        "bomb_moving_direction": spaces.Box(0.0, 4.0, grid, np.float64),
        "flame_life": spaces.Box(0.0, 3.0, grid, np.float64),
        "game_type": spaces.Discrete(len(GameType) + 1),
        "position": spaces.Box(0, n - 1, (2,), np.int64),
        "blast_strength": spaces.Discrete(config.blast_cap + 1),
        "can_kick": spaces.Discrete(2),
        "teammate": spaces.Discrete(_ITEM_CODES),
        "ammo": spaces.Discrete(MAX_AMMO + 1),
        "enemies": spaces.Box(0, _ITEM_CODES - 1, (MAX_ENEMIES,), np.int64),
        "step_count": spaces.Discrete(config.max_steps + 1),
    })


def dict_observation(obs: dict[str, Any], config: GameConfig) -> dict[str, Any]:
    """A playground observation dict (`env.observe.observe`) as a sample of
    `dict_observation_space`: the same fields with fixed shapes and numpy types."""
    alive = np.zeros(config.num_agents, np.int8)
    for code in obs["alive"]:
        alive[int(code) - AGENT0] = 1
    enemies = np.full(MAX_ENEMIES, AGENT_DUMMY, np.int64)
    for i, code in enumerate(obs["enemies"][:MAX_ENEMIES]):
        enemies[i] = int(code)
    return {
        "alive": alive,
        "board": np.array(obs["board"], dtype=np.uint8),
        "bomb_blast_strength": np.array(obs["bomb_blast_strength"], dtype=np.float64),
        "bomb_life": np.array(obs["bomb_life"], dtype=np.float64),
        "bomb_moving_direction": np.array(obs["bomb_moving_direction"], dtype=np.float64),
        "flame_life": np.array(obs["flame_life"], dtype=np.float64),
        "game_type": np.int64(obs["game_type"]),
        "position": np.array(obs["position"], dtype=np.int64),
        "blast_strength": np.int64(obs["blast_strength"]),
        "can_kick": np.int64(bool(obs["can_kick"])),
        "teammate": np.int64(int(obs["teammate"])),
        "ammo": np.int64(obs["ammo"]),
        "enemies": enemies,
        "step_count": np.int64(obs["step_count"]),
    }


def learner_outcome(result: dict[str, Any], learner: int, game_over: bool) -> str:
    """``"win"``, ``"loss"`` or ``"tie"`` for the learner, from the game's ``info`` at the end
    of its episode. ``game_over`` False: the episode ended with the game still going (an
    FFA learner that died), a loss. A game won by others is a loss; a tie (everyone dead in
    one step, or the step limit) is a tie."""
    if not game_over:
        return "loss"
    if result["result"] == Result.Win:
        return "win" if learner in result.get("winners", ()) else "loss"
    return "tie"


def _decided(alive: list[int], config: GameConfig, learner: int) -> bool:
    """Whether the game's result is settled for the learner (not merely out of time), given
    the ids of the agents alive."""
    if config.game_type == GameType.Team:
        return not alive or any(set(alive) <= set(team) for team in config.teams)
    return len(alive) <= 1 or learner not in alive


class PommermanGymEnv(gymnasium.Env):
    """One learner against opponents, stepped by the compiled kernel.

    ``PommermanGymEnv(config="mini", opponent="static", observation="planes", learner=0,
    render_mode=None, cell_px=16, max_steps=None, engine="kernel")``.

    ## Actions
    ``Discrete(6)``: Stop, Up, Down, Left, Right, Bomb.

    ## Observation
    ``observation="planes"``: the network's 28 feature planes of the learner
    (`env.features`), ``Box(0, 1, (28, n, n), float32)``. ``observation="dict"``: the
    playground's observation dict as a ``Dict`` space (`dict_observation` says how its
    fields are made fixed-size: ``alive`` one flag per agent, ``enemies`` padded with
    AgentDummy (9) to 3, ``position`` an array; ``game_env``, a constant string, is left
    out). Team games show fog outside the learner's view.

    ## Opponents and seat
    ``opponent`` is one `env.agents.make_agent` spec for every other seat, or a list with
    one spec per other seat in id order (``mcts:...`` needs ``import planner_service``,
    ``policy:...`` needs ``import workers``). They are rebuilt at every reset with seeds
    drawn from the env's generator. ``learner`` is the learner's agent id, or ``"random"``
    to draw it every episode.

    ## Rewards
    The learner's game reward each step: +1 win, -1 loss or tie at the step limit, 0
    otherwise (in FFA -1 in the step it dies).

    ## Episode end
    ``terminated`` when the game is decided for the learner: it died, or at most one agent
    (one team) is left. In team games a learner that dies while its teammate lives has no
    more moves to make: the env plays the rest of the game (the learner standing still)
    within that step and returns the team's result. ``truncated`` when the step limit
    (``max_steps``, 800 by default) ends a game still undecided. ``info`` has ``learner``
    and ``step_count``, and at the end of the episode the learner's view of it
    (`learner_outcome`): ``outcome`` (``"win"``, ``"loss"`` or ``"tie"`` for the learner),
    ``suicide`` (its own bomb killed it), ``episode_return`` and ``episode_length`` (its
    steps), for Monitor-style loggers (``Monitor(env, info_keywords=("outcome",
    "suicide"))``); and the game's own ``result`` (``Win``: *someone* won, ``Tie``, or
    ``Incomplete`` for an FFA learner that died while others play on) and ``winners``.

    ## Seeding
    One generator per env: ``reset(seed=k)`` fixes the board and the opponents' seeds, so
    the whole episode given the learner's actions; ``reset()`` draws the next one.

    ## Render
    ``render_mode="rgb_array"``: `env.replays.render.render_rgb` of the board (``cell_px`` pixels a
    cell); ``"ansi"``: the text board and its status line.

    ## Engine
    As `PommermanEnv`'s: ``engine="kernel"`` (the default) steps the packed state with the
    compiled kernel and encodes the planes from it (`env.compiled.kernel_obs.PlaneEncoder`),
    unpacking a `State` only for an opponent that ``wants_state``, `render` or `state`;
    ``engine="reference"`` steps the readable `env.rules.step`. Both play the same episodes
    step for step (`tests/test_gym_env.py`).
    """

    metadata = {"render_modes": ["rgb_array", "ansi"], "render_fps": 8}

    def __init__(self, config: str | GameConfig = "mini",
                 opponent: str | Sequence[str] = "static", observation: str = "planes",
                 learner: int | str = 0, render_mode: str | None = None, cell_px: int = 16,
                 max_steps: int | None = None, engine: str = "kernel") -> None:
        cfg = adapter_config(config, max_steps, observation, render_mode,
                             self.metadata["render_modes"])
        self.config = cfg
        self.engine = checked_engine(engine)
        if learner != "random" and not (isinstance(learner, (int, np.integer))
                                        and 0 <= learner < cfg.num_agents):
            raise ValueError(f"learner must be an agent id 0..{cfg.num_agents - 1} or "
                             f"'random', got {learner!r}")
        others = cfg.num_agents - 1
        specs = [opponent] * others if isinstance(opponent, str) else list(opponent)
        if len(specs) != others:
            raise ValueError(f"{cfg.name} has {others} opponent seats; {len(specs)} opponent "
                             f"specs given")
        for spec in specs:
            make_agent(spec, seed=0).shutdown()  # refuse a bad spec now, not at the first reset
        self.opponent_specs = specs
        self.observation = observation
        self.learner_choice = learner
        self.render_mode = render_mode
        self.cell_px = cell_px
        n = cfg.board_size
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        if observation == "planes":
            self.observation_space = spaces.Box(0.0, 1.0, (NUM_PLANES, n, n), np.float32)
        else:
            self.observation_space = dict_observation_space(cfg)
        self.learner = 0 if learner == "random" else int(learner)
        self.opponents: dict[int, Agent] = {}
        self._game = PommermanEnv(cfg, engine=engine)
        self._encoder: FeatureEncoder | PlaneEncoder | None = None
        self._started = False
        self._obs: list[dict[str, Any]] | None = None  # every agent's, of this step; lazily
        self._over = False
        self._return = 0.0
        self._length = 0
        self._suicide = False

    @property
    def state(self) -> State:
        """The current game state (with the kernel engine, unpacked when asked for)."""
        if not self._started:
            raise RuntimeError("call reset() before using the env")
        return self._game.state

    @state.setter
    def state(self, state: State) -> None:
        """Go on from ``state`` (a position set up by hand) in the current episode: the
        learner's feature tracking starts afresh there; the opponents keep their memories."""
        if not self._started:
            raise RuntimeError("call reset() before using the env")
        self._obs = self._game.start(state)
        if self.engine == "kernel":
            self._encoder.reset(self.learner)
        else:
            self._encoder.reset()
        self._over = False

    def _observations(self) -> list[dict[str, Any]]:
        """Every agent's observation dict of the current step, built once when first asked."""
        if self._obs is None:
            self._obs = self._game.observations()
        return self._obs

    def _observe(self) -> Any:
        if self.observation == "dict":
            return dict_observation(self._observations()[self.learner], self.config)
        if self.engine == "kernel":
            return self._game.planes(self._encoder)
        return self._encoder.encode(self._observations()[self.learner])

    def _info(self, result: dict | None = None, game_over: bool = False) -> dict[str, Any]:
        info: dict[str, Any] = {"learner": self.learner, "step_count": self._game.step_count}
        if result is not None:
            info["outcome"] = learner_outcome(result, self.learner, game_over)
            info["suicide"] = self._suicide
            info["episode_return"] = self._return
            info["episode_length"] = self._length
            info["result"] = result["result"].name
            if "winners" in result:
                info["winners"] = list(result["winners"])
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        if self.learner_choice == "random":
            self.learner = int(rng.integers(self.config.num_agents))
        self._obs = self._game.start(new_game(self.config, rng))
        self._started = True
        seats = [i for i in range(self.config.num_agents) if i != self.learner]
        self.close()  # the last episode's opponents are done
        self.opponents = {}
        for seat, spec in zip(seats, self.opponent_specs):
            agent = make_agent(spec, seed=int(rng.integers(2**63)))
            agent.init_agent(seat, self.config)
            agent.reset()
            self.opponents[seat] = agent
        if self.engine == "kernel":
            self._encoder = PlaneEncoder(self.config, self.learner)
        else:
            self._encoder = FeatureEncoder(self.config, self.learner)
        self._over = False
        self._return, self._length, self._suicide = 0.0, 0, False
        return self._observe(), self._info()

    def _joint(self, alive: list[int], action: int) -> list[int]:
        actions = [STOP] * self.config.num_agents
        kernel = self.engine == "kernel"
        for i in alive:
            if i == self.learner:
                continue
            agent = self.opponents[i]
            # On the kernel engine, an opponent that reads no observation (Static) or reads
            # the packed state (the compiled rule-based agent) costs no observation dict,
            # and only a state-reading one (a planner) costs an unpacked `State`.
            if type(agent) is StaticAgent:  # a subclass may act otherwise
                continue
            if kernel and type(agent) is CompiledRuleBasedAgent:
                actions[i] = int(agent.act_packed(self._game.packed))
                continue
            state = self._game.state if agent.wants_state else None
            actions[i] = int(ask(agent, self._observations()[i], state))
        actions[self.learner] = action
        return actions

    def _advance(self, actions: list[int]) -> tuple[list[int], bool, dict]:
        self._obs = None
        return self._game.advance(actions)

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if self._over:
            raise RuntimeError("the episode is over; call reset()")
        # A plain int (what most callers pass) is checked here; the rest by Gymnasium.
        if not (type(action) is int and 0 <= action < NUM_ACTIONS) and \
                not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        game = self._game
        rewards, done, info = self._advance(self._joint(game.alive_ids(), int(action)))
        # The paper's suicide: the learner's death (this step) was its own bomb's doing.
        self._suicide = self.learner in info.get("burned_by", {}).get(self.learner, ())
        # In team games a dead learner's team may still win or lose: play the game out.
        alive = game.alive_ids()
        while not done and self.learner not in alive and self.config.game_type == GameType.Team:
            rewards, done, info = self._advance(self._joint(alive, STOP))
            alive = game.alive_ids()
        reward = float(rewards[self.learner])
        self._return += reward
        self._length += 1
        terminated = _decided(alive, self.config, self.learner)
        truncated = not terminated and done
        self._over = terminated or truncated
        if self._over:
            for seat, agent in self.opponents.items():
                agent.episode_end(int(rewards[seat]))
        return (self._observe(), reward, terminated, truncated,
                self._info(info if self._over else None, game_over=done))

    def close(self) -> None:
        """Shut the opponents down (`Agent.shutdown`); a later `reset` builds new ones."""
        for agent in getattr(self, "opponents", {}).values():
            agent.shutdown()
        self.opponents = {}

    def render(self):
        if self.render_mode == "rgb_array":
            return render_rgb(self.state, self.cell_px)
        if self.render_mode == "ansi":
            return render_text(self.state)
        return None


def register() -> None:
    """Register `ENV_ID` with Gymnasium (done on import; harmless to repeat)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=f"{__name__}:PommermanGymEnv")


register()

__all__ = ["ENV_ID", "PommermanGymEnv", "dict_observation", "dict_observation_space",
           "learner_outcome", "register"]
