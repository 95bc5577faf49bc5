"""Pommerman: a pure, fast simulator of the public playground's v0 rules.

The public API, used by the planner, the workers and outside tools::

    from env import new_game, step, state_to_dict, state_from_dict
    s = new_game("mini", seed=0)
    s, rewards, done, info = step(s, [0, 5])

The rooms of the package, from the bottom up:

- the pure game, at this level: constants, configs, the immutable `State`, the rules
  (`step`), boards, observations, feature planes, ASCII boards, and what is built on them
  alone: matches between agents (`play`) and the suicide analysis (`analysis`);
- `compiled/`: the numba twin of the step on a packed state, the planes built from it and
  the rule-based agent's decision on it;
- `agents/`: the agent interface and registry, the static, random and rule-based agents
  (``rule-based-py`` readable, ``rule-based`` compiled on `compiled/`, loaded only when
  asked for), the escape check and action filter (`agents.safety`), playground agents;
- `adapters/`: `PommermanEnv`, Gymnasium and PettingZoo;
- `replays/`: replay files, rendering and the web viewer.

Importing `env` loads the pure game only (no numba, no torch). The playground-style
`PommermanEnv`, which steps the compiled kernel, is ``from env.adapters.pomme_env import
PommermanEnv``.
"""
from __future__ import annotations

from .board import new_game
from .config import CONFIGS, GameConfig, get_config
from .constants import Action, GameType, Item, Result
from .rules import StepResult, outcome, step
from .state import (AgentState, Bomb, Flame, State, StateFormatError, state_from_dict,
                    state_from_reference_json, state_to_dict)

__all__ = [
    "Action", "AgentState", "Bomb", "CONFIGS", "Flame", "GameConfig", "GameType", "Item",
    "Result", "State", "StateFormatError", "StepResult", "get_config", "new_game", "outcome",
    "state_from_dict", "state_from_reference_json", "state_to_dict", "step",
]

