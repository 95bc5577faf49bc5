"""Pommerman: a pure, fast simulator of the public playground's v0 rules.

The public API, used by the planner, the workers and outside tools::

    from env import new_game, step, state_to_dict, state_from_dict
    s = new_game("mini", seed=0)
    s, rewards, done, info = step(s, [0, 5])
"""
from __future__ import annotations

from .board import new_game
from .config import CONFIGS, GameConfig, get_config
from .constants import Action, GameType, Item, Result
from .rules import StepResult, outcome, step
from .pomme_env import PommermanEnv
from .state import (AgentState, Bomb, Flame, State, StateFormatError, state_from_dict,
                    state_from_reference_json, state_to_dict)

__all__ = [
    "Action", "AgentState", "Bomb", "CONFIGS", "Flame", "GameConfig", "GameType", "Item",
    "PommermanEnv",
    "Result", "State", "StateFormatError", "StepResult", "get_config", "new_game", "outcome",
    "state_from_dict", "state_from_reference_json", "state_to_dict", "step",
]
