"""A trained policy as an agent of the public playground (the ``pommerman`` package)::

    import pommerman
    from pommerman.agents import SimpleAgent
    import workers

    agent = workers.make_playground_agent("runs/train-1", mode="greedy")
    env = pommerman.make("OneVsOne-v0", [agent, SimpleAgent()])

The agent is the network of `workers.policy_agent.PolicyAgent` behind the playground's agent
interface: ``init_agent(id, game_type)``, ``act(obs, action_space)``, ``episode_end(reward)``,
``shutdown()``. When the playground is importable its class subclasses
``pommerman.agents.BaseAgent`` (so the playground's env finds the character it keeps the
agent's position and abilities in); otherwise it is a plain class with the same methods.

It reads the playground's observation dicts, whose types differ from ours (`from_playground`
turns them into `env.observe.observe`'s): ``teammate``/``enemies`` are the playground's
``Item`` enum members, ``alive`` may hold them too, ``position`` is a tuple of numpy
integers, the board's dtype is the playground's. The game's config (board size, game type,
players) is taken from ``init_agent`` and the first observation.

The class defines no ``reset``: the playground's env calls ``agent.reset(...)`` to place the
agent's character, which ``BaseAgent`` forwards to. A new episode is seen by ``episode_end``
and by the step count starting again.
"""
from __future__ import annotations

import contextlib
import numbers
import sys
from pathlib import Path
from typing import Any

import numpy as np

from env.config import CONFIGS, GameConfig
from env.constants import GameType, Item

from .policy_agent import MODES, PolicyAgent, load_policy

MAPS = ("bomb_blast_strength", "bomb_life", "bomb_moving_direction", "flame_life")
REQUIRED = ("board", *MAPS, "position", "ammo", "blast_strength", "can_kick", "teammate",
            "enemies", "alive")
# The playground's env names for our configs (its OneVsOne-v0 is our OneVsOne-v0, 8x8).
_PREFERRED = ("OneVsOne-v0", "ffa", "team")


def _code(value: Any, what: str) -> int:
    """An ``Item`` member (the playground's or ours) or an integer, as an int."""
    raw = getattr(value, "value", value)
    if isinstance(raw, (bool, np.bool_)) or not isinstance(raw, numbers.Integral):
        raise ValueError(f"playground observation: {what} must be an item code, got {value!r}")
    return int(raw)


def from_playground(obs: dict[str, Any], step_count: int) -> dict[str, Any]:
    """The playground's observation dict as `env.observe.observe` builds it (checked: a
    missing field or a board of the wrong shape is refused with its name). ``step_count``
    fills in the field for playground versions whose observations lack it."""
    if not isinstance(obs, dict):
        raise ValueError(f"playground observation must be a dict, got {type(obs).__name__}")
    missing = [k for k in REQUIRED if k not in obs]
    if missing:
        raise ValueError(f"playground observation lacks {', '.join(missing)}")
    board = np.asarray(obs["board"])
    if board.ndim != 2 or board.shape[0] != board.shape[1]:
        raise ValueError(f"playground observation: board must be square, got shape "
                         f"{board.shape}")
    out = dict(obs)
    out["board"] = board.astype(np.uint8)
    for key in MAPS:
        out[key] = np.asarray(obs[key], dtype=np.float64)
        if out[key].shape != board.shape:
            raise ValueError(f"playground observation: {key} has shape {out[key].shape}, "
                             f"the board {board.shape}")
    position = tuple(int(v) for v in obs["position"])
    if len(position) != 2:
        raise ValueError(f"playground observation: position must be (row, col), got "
                         f"{obs['position']!r}")
    out["position"] = position
    out["teammate"] = _code(obs["teammate"], "teammate")
    out["enemies"] = [_code(e, "enemies") for e in obs["enemies"]]
    out["alive"] = [_code(a, "alive") for a in obs["alive"]]
    for key in ("ammo", "blast_strength"):
        out[key] = int(obs[key])
    out["can_kick"] = bool(obs["can_kick"])
    out["step_count"] = int(obs.get("step_count", step_count))
    return out


def config_for(game_type: int, board_size: int, agents: int) -> GameConfig:
    """Our config of a playground game: its game type, board size and number of players."""
    if game_type == GameType.TeamRadio:
        raise ValueError("a policy cannot play TeamRadio games (radio messages are not "
                         "supported)")
    fits = [c for c in CONFIGS.values() if int(c.game_type) == int(game_type)
            and c.board_size == board_size and c.num_agents == agents]
    if not fits:
        raise ValueError(f"no config here for a playground game of type {game_type}, "
                         f"{board_size}x{board_size}, {agents} players")
    return min(fits, key=lambda c: (c.name not in _PREFERRED, c.name))


class PlaygroundPolicy:
    """The playground agent interface around a `PolicyAgent` (see the module docstring).
    Its attributes carry a ``_policy`` prefix: the playground's ``BaseAgent`` forwards
    unknown attributes to the agent's character (``position``, ``ammo``, ...)."""

    def __init__(self, policy: PolicyAgent, character: Any = None) -> None:
        base = _base_agent()
        if base is not None:
            if character is None:
                base.__init__(self)
            else:
                base.__init__(self, character)
        self._policy = policy
        self._policy_id: int | None = None
        self._policy_game_type: int | None = None
        self._policy_config: GameConfig | None = None
        self._policy_steps = 0

    def init_agent(self, id_: int, game_type: Any) -> None:
        base = _base_agent()
        if base is not None:
            base.init_agent(self, id_, game_type)
        self._policy_id = int(id_)
        self._policy_game_type = int(getattr(game_type, "value", game_type))
        self._policy_config = None  # known at the first observation (its board size)

    def act(self, obs: dict[str, Any], action_space: Any = None) -> int:
        if self._policy_id is None:
            raise ValueError("init_agent(id, game_type) must be called before act")
        observation = from_playground(obs, self._policy_steps)
        if observation["step_count"] < self._policy_steps:  # a new episode began
            self._policy.reset()
        self._policy_steps = observation["step_count"] + 1
        if self._policy_config is None:
            n = observation["board"].shape[0]
            dummy = int(Item.AgentDummy)  # pads teammate and enemies where there is none
            agents = (1 + (observation["teammate"] != dummy)
                      + sum(e != dummy for e in observation["enemies"]))
            self._policy_config = config_for(self._policy_game_type, n, agents)
            self._policy.init_agent(self._policy_id, self._policy_config)
        return int(self._policy.act(observation))

    def episode_end(self, reward: Any) -> None:
        self._policy.reset()
        self._policy_steps = 0

    def shutdown(self) -> None:
        pass

    def __repr__(self) -> str:
        return (f"PlaygroundPolicy({self._policy.source}:{self._policy.mode}, "
                f"version={self._policy.version})")


@contextlib.contextmanager
def _quiet_stdout():
    # The playground prints to stdout when imported without a display: keep stdout clean.
    with contextlib.redirect_stdout(sys.stderr):
        yield


_BASES: dict[str, Any] = {}


def _base_agent() -> Any | None:
    """The playground's ``BaseAgent`` when it imports, else None (looked up once)."""
    if "base" not in _BASES:
        try:
            with _quiet_stdout():
                from pommerman.agents import BaseAgent
            _BASES["base"] = BaseAgent
        except Exception:  # noqa: BLE001 (absent or broken: the plain class then)
            _BASES["base"] = None
    return _BASES["base"]


def playground_policy_class() -> type:
    """`PlaygroundPolicy`, deriving from the playground's ``BaseAgent`` where it imports."""
    base = _base_agent()
    if base is None:
        return PlaygroundPolicy
    if "class" not in _BASES:
        _BASES["class"] = type("PlaygroundPolicy", (PlaygroundPolicy, base),
                               {"__module__": __name__, "__doc__": PlaygroundPolicy.__doc__})
    return _BASES["class"]


def make_playground_agent(run_dir: str | Path, mode: str = "greedy",
                          seed: int | None = None) -> PlaygroundPolicy:
    """A playground agent that acts with the network of ``run_dir`` (a run directory, its
    ``checkpoints/`` or a checkpoint file: its newest checkpoint now). ``mode``: ``greedy``
    (the most likely action) or ``sample`` (drawn with a generator seeded by ``seed``)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    version, model, file = load_policy(run_dir)
    return playground_policy_class()(PolicyAgent(model, mode, seed, str(file), version))


__all__ = ["PlaygroundPolicy", "config_for", "from_playground", "make_playground_agent",
           "playground_policy_class"]
