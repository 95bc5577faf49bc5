"""Numeric constants of the game, as the public reference (playground v0) defines them."""
from __future__ import annotations

from enum import IntEnum


class Item(IntEnum):
    """Board cell codes (``constants.Item`` in the reference)."""

    Passage = 0
    Rigid = 1
    Wood = 2
    Bomb = 3
    Flames = 4
    Fog = 5
    ExtraBomb = 6
    IncrRange = 7
    Kick = 8
    AgentDummy = 9
    Agent0 = 10
    Agent1 = 11
    Agent2 = 12
    Agent3 = 13


class Action(IntEnum):
    Stop = 0
    Up = 1
    Down = 2
    Left = 3
    Right = 4
    Bomb = 5


class GameType(IntEnum):
    FFA = 1
    Team = 2
    TeamRadio = 3
    OneVsOne = 4


class Result(IntEnum):
    Win = 0
    Loss = 1
    Tie = 2
    Incomplete = 3


PASSAGE, RIGID, WOOD, BOMB, FLAMES, FOG = 0, 1, 2, 3, 4, 5
EXTRA_BOMB, INCR_RANGE, KICK, AGENT_DUMMY, AGENT0 = 6, 7, 8, 9, 10
POWERUPS = frozenset((EXTRA_BOMB, INCR_RANGE, KICK))

STOP, UP, DOWN, LEFT, RIGHT, LAY_BOMB = 0, 1, 2, 3, 4, 5
NUM_ACTIONS = 6
ACTION_NAMES = ("stop", "up", "down", "left", "right", "bomb")

DEFAULT_BLAST_STRENGTH = 2
DEFAULT_BOMB_LIFE = 9
# A new bomb is created with life 9 + 1 and ticked in the same step, so it shows 9.
NEW_BOMB_LIFE = DEFAULT_BOMB_LIFE + 1
NEW_FLAME_LIFE = 2
MAX_AMMO = 10
MAX_STEPS = 800
AGENT_VIEW_SIZE = 4

# The rule-based agent's parameters, shared by the readable agent (`env.agents.rule_based`)
# and its compiled twin (`env.compiled.rule_based`), which must agree on every one.
RULE_SEARCH_DEPTH = 10
"""Depth of its breadth-first search."""
RULE_ENEMY_RANGE, RULE_POWERUP_RANGE, RULE_WOOD_RANGE = 3, 2, 2
"""How far (steps) it goes for an enemy, a power-up and wood."""
RULE_RECENT_LENGTH = 6
"""How many of its last cells it avoids when wandering."""
RULE_WARINESS = 2
"""Its default wariness (``rule-based:N``)."""
RULE_HORIZON = NEW_BOMB_LIFE + 4
"""Steps its escape check looks ahead: a new bomb's life and its flames, plus one."""
RULE_FLAME_STEPS = NEW_FLAME_LIFE + 1
"""Steps a blast burns (its step and the flame's life)."""
# Its random stream, SplitMix64 (Steele, Lea and Flood): the increment and the two
# multipliers of the output mix. Both agents draw with them, so both draw the same numbers.
SPLITMIX_GAMMA = 0x9E3779B97F4A7C15
SPLITMIX_MIX1 = 0xBF58476D1CE4E5B9
SPLITMIX_MIX2 = 0x94D049BB133111EB
