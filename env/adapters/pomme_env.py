"""A stateful, playground-style wrapper around the pure game (``reset``/``step``/``act``)."""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..agents.base import Agent
from ..agents.joint import joint_action
from ..ascii import board_to_text
from ..board import new_game
from ..config import GameConfig, get_config
from ..constants import AGENT0, NUM_ACTIONS, GameType, Result
from ..compiled.kernel import (AGENT_ALIVE, AGENT_AMMO, AGENT_BLAST_STRENGTH, AGENT_CAN_KICK,
                     AGENT_FIELDS, AGENT_POSITION, C_AGENT, H_STEP, Workspace, layout, pack,
                     death_info, step_inplace, unpack)
from ..compiled.jit_cache import refresh_caches
from ..compiled.kernel_obs import observe_into
from ..features import NUM_PLANES
from ..observe import GAME_ENV, _teammate_and_enemies, observe_all
from ..rules import outcome, step
from ..state import State

ENGINES = ("kernel", "reference")


def checked_engine(engine: str) -> str:
    """``engine`` if it is one of `ENGINES`; else a ValueError that names them (every
    adapter checks before it builds its opponents, so a typo costs nothing)."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    return engine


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
    has ``result`` (`Result.Win`/`Tie`/`Incomplete`), ``winners`` on a win, and on a step
    where someone died ``deaths`` (agent id -> owners of that step's blasts on its cell) and
    ``burned_by`` (agent id -> owners of every flame on its cell: its own id there is a
    suicide by the paper's count). Call `reset` again after ``done``.

    ## Other entry points
    ``start(state)`` begins an episode at a given position; ``advance(actions)`` is `step`
    without the observations (``(rewards, done, info)``), for callers that read the position
    otherwise: ``packed`` (the kernel's packed state, read-only), ``state``, ``alive_ids()``,
    ``step_count``, or ``observations()`` when they need them.

    Seeding: one ``numpy.random.Generator`` per env. ``reset(seed=k)`` reseeds it, so the same
    seed gives the same board; ``reset()`` draws the next board from the same generator (for
    ``mini``, new corners, walls, wood and power-ups every episode).

    ## Engine
    ``engine="kernel"`` (the default) steps a packed copy of the state with the compiled
    kernel (`env.compiled.kernel`) and builds the observation arrays from it in one compiled call
    (`env.compiled.kernel_obs.observe_into`); `state` is unpacked only when asked for.
    ``engine="reference"`` steps `env.rules.step` and observes with `env.observe`: the
    readable reference, which `tests/test_pomme_env.py` holds the kernel engine to
    (observations, rewards, done and info alike, step after step).
    """

    def __init__(self, config: str | GameConfig, agents: Sequence[Agent] | None = None,
                 training_agent: int | None = None, engine: str = "kernel") -> None:
        self.engine = checked_engine(engine)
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
        self._started = False
        self._done = False
        if engine == "kernel":
            cfg = self.config
            self._layout = layout(cfg)
            self._ws = Workspace(cfg)
            refresh_caches()  # once per process: no stale compiled code in a changed tree
            self._s = np.zeros(self._layout.size, dtype=np.int32)
            self._acts = np.zeros(k, dtype=np.int64)
            self._view = -1 if cfg.view_size is None else cfg.view_size
            self._a0 = int(self._layout.cfg[C_AGENT])
            # What an observation holds that never changes within a config.
            probe = new_game(cfg, 0)
            self._mates = [_teammate_and_enemies(probe, i) for i in range(k)]
            self._team = cfg.game_type == GameType.Team

    @property
    def state(self) -> State:
        """The current game state (a value: keeping it is safe, `step` makes a new one)."""
        if not self._started:
            raise RuntimeError("call reset() before using the env")
        if self._state is None:
            self._state = unpack(self._s, self.config)
        return self._state

    @property
    def done(self) -> bool:
        return self._done

    def reset(self, seed: int | None = None) -> list[dict[str, Any]]:
        """Start a new episode (reseeding the env's generator when ``seed`` is given)."""
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        return self.start(new_game(self.config, self.np_random))

    def start(self, state: State) -> list[dict[str, Any]]:
        """Start an episode at ``state`` (a board drawn elsewhere, or a position set up by
        hand) and return every agent's observation of it; the agents are reset as by `reset`."""
        if state.config != self.config:
            raise ValueError(f"the state is of config {state.config.name}, the env plays "
                             f"{self.config.name}")
        if self.engine == "kernel":
            pack(state, self._s)  # first: a state the kernel cannot hold changes nothing
        self._state = state
        self._started = True
        self._done = False
        if self.agents is not None:
            for agent in self.agents:
                agent.reset()
        return self.observations()

    def planes(self, encoder: Any) -> np.ndarray:
        """The current step's planes by ``encoder`` (an `env.compiled.kernel_obs.PlaneEncoder`
        of one agent) from the packed state, in a new array: callers keep observations."""
        n = self.config.board_size
        return encoder.encode(self.packed, np.empty((NUM_PLANES, n, n), dtype=np.float32))

    @property
    def packed(self) -> np.ndarray:
        """The kernel engine's packed state (`env.compiled.kernel` layout): what
        `env.compiled.kernel_obs.PlaneEncoder` and the compiled rule-based agent read without
        unpacking a `State`. The env's own array, which every step overwrites: read it, copy
        it to keep it, never write it. (Not a read-only view: numba compiles each function
        a second time for read-only arrays.)"""
        if self.engine != "kernel":
            raise RuntimeError("the packed state exists only with engine='kernel'")
        if not self._started:
            raise RuntimeError("call reset() before using the env")
        return self._s

    @property
    def step_count(self) -> int:
        """The steps played in this episode."""
        if self.engine == "reference":
            return self.state.step_count
        if not self._started:
            raise RuntimeError("call reset() before using the env")
        return int(self._s[H_STEP])

    def alive_ids(self) -> list[int]:
        """The ids of the agents alive now."""
        if self.engine == "reference":
            return self.state.alive_ids()
        if not self._started:
            raise RuntimeError("call reset() before using the env")
        s, a0 = self._s, self._a0
        return [i for i in range(self.config.num_agents)
                if s[a0 + AGENT_FIELDS * i + AGENT_ALIVE]]

    def observations(self) -> list[dict[str, Any]]:
        """Every agent's observation of the current state."""
        if self.engine == "reference":
            return observe_all(self.state)
        if not self._started:
            raise RuntimeError("call reset() before using the env")
        return self._observe_packed()

    def _observe_packed(self) -> list[dict[str, Any]]:
        cfg, s, a0 = self.config, self._s, self._a0
        k, n = cfg.num_agents, cfg.board_size
        # Fresh arrays every step (callers keep observations), one block per kind.
        boards = np.empty((k, n, n), dtype=np.uint8)
        maps = np.empty((k, 4, n, n), dtype=np.float64)
        observe_into(self._layout.cfg, s, self._view, boards, maps)
        rows = s[a0:a0 + AGENT_FIELDS * k].reshape(k, AGENT_FIELDS).tolist()
        alive = [AGENT0 + i for i in range(k) if rows[i][AGENT_ALIVE]]
        step_count = int(s[H_STEP])
        game_type = int(cfg.game_type)
        out = []
        for i in range(k):
            row = rows[i]
            r, c = divmod(row[AGENT_POSITION], n)
            teammate, enemies = self._mates[i]
            m = maps[i]
            out.append({
                "alive": list(alive),
                "board": boards[i],
                "bomb_blast_strength": m[0],
                "bomb_life": m[1],
                "bomb_moving_direction": m[2],
                "flame_life": m[3],
                "game_type": game_type,
                "game_env": GAME_ENV,
                "position": (np.int64(r), np.int64(c)),
                "blast_strength": row[AGENT_BLAST_STRENGTH],
                "can_kick": bool(row[AGENT_CAN_KICK]),
                "teammate": teammate,
                "ammo": row[AGENT_AMMO],
                "enemies": list(enemies),
                "step_count": step_count,
            })
        return out

    def act(self, observations: Sequence[dict[str, Any]]) -> list[int]:
        """Ask every living agent for its action (Stop for the dead). Agents with
        ``wants_state`` also get the true state."""
        if self.agents is None:
            raise RuntimeError("act() needs the env to be built with agents")
        return joint_action(self.state, self.agents, observations)

    def step(self, actions: Sequence[int]) -> tuple[list[dict[str, Any]], list[int], bool, dict]:
        """Play one joint action: ``(observations, rewards, done, info)``."""
        rewards, done, info = self.advance(actions)
        return self.observations(), rewards, done, info

    def advance(self, actions: Sequence[int]) -> tuple[list[int], bool, dict]:
        """`step` without the observations: ``(rewards, done, info)``, for a caller that reads
        the new position another way (`packed`, `state`, `observations` when it needs them)."""
        if not self._started:
            raise RuntimeError("call reset() before using the env")
        if self._done:
            raise RuntimeError("the episode is over; call reset()")
        k = self.config.num_agents
        if len(actions) != k:
            raise ValueError(f"expected {k} actions, got {len(actions)}")
        for i, a in enumerate(actions):
            if not (isinstance(a, (int, np.integer)) and 0 <= a < NUM_ACTIONS):
                raise ValueError(f"agent {i}: action {a!r} is not an int in 0..5")
        if self.engine == "kernel":
            rewards, done, info = self._advance_packed(actions)
        else:
            result = step(self.state, [int(a) for a in actions])
            rewards, done, info = list(result.rewards), result.done, result.info
            if self.training_agent is not None:
                done, rewards, end_info = outcome(result.state, self.training_agent)
                for key in ("deaths", "burned_by"):
                    if key in info:
                        end_info[key] = info[key]
                info = end_info
            self._state = result.state
        self._done = done
        if done and self.agents is not None:
            for i, agent in enumerate(self.agents):
                agent.episode_end(int(rewards[i]))
        return list(rewards), done, info

    def _advance_packed(self, actions: Sequence[int]) -> tuple[list[int], bool, dict]:
        lay, ws = self._layout, self._ws
        self._acts[:] = actions
        done = bool(step_inplace(lay.cfg, lay.neighbors, self._s, self._acts, ws.ints,
                                 ws.cells, ws.rewards, ws.deaths))
        self._state = None
        if self.training_agent is not None:
            # The training agent's own ending: the reference's outcome on the unpacked state.
            done, rewards, info = outcome(self.state, self.training_agent)
        else:
            rewards = ws.rewards.tolist()
            info = self._info(rewards, done)
        info.update(death_info(ws.deaths))
        return rewards, done, info

    def _info(self, rewards: list[int], done: bool) -> dict:
        """`env.rules.outcome`'s info, from the kernel's rewards and done flag."""
        if not done:
            return {"result": Result.Incomplete}
        if self._team:
            if rewards == [-1] * len(rewards):
                return {"result": Result.Tie}
            return {"result": Result.Win, "winners": [i for i, r in enumerate(rewards) if r == 1]}
        s, a0 = self._s, self._a0
        alive = [i for i in range(len(rewards)) if s[a0 + AGENT_FIELDS * i + AGENT_ALIVE]]
        if len(alive) != 1:
            return {"result": Result.Tie}
        return {"result": Result.Win, "winners": alive}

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

    def close(self) -> None:
        """The reference's ``close``: every agent's `Agent.shutdown`."""
        for agent in self.agents or ():
            agent.shutdown()

    def run_episode(self, seed: int | None = None) -> tuple[list[int], dict]:
        """Play one episode with the env's agents; returns the last rewards and info."""
        obs = self.reset(seed)
        while True:
            obs, rewards, done, info = self.step(self.act(obs))
            if done:
                return rewards, info


__all__ = ["ENGINES", "PommermanEnv", "checked_engine"]
