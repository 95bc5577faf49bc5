"""Which actions keep an agent alive: the action filter.

An action is *safe* for an agent when, after it, some sequence of the agent's own later moves
outlives every blast that is already known: the bombs on the board played forward (their
lives, chain explosions, wood burnt by earlier blasts, kicked bombs along their paths) and the
flames still burning, with every other agent standing still. Laying a bomb is safe when an
escape exists with that bomb added. This is the rule-based agent's time-aware escape check
(`env.agents.rule_based.danger` and `outlook`), applied to all six actions at once.

What it does not see: bombs other agents will lay later, agents that move into the way, and
kicks the agent itself could make (a move into a bomb counts as blocked). Against an opponent
that stands still (``static``) it is exact in what it promises: an agent that only ever takes
safe actions never dies by its own bombs (``tests/test_safety.py`` plays such games).

A move that is blocked (a wall, a bomb, the board's edge) is a stay in the rules, so it is as
safe as ``stop``. When no action is safe, the actions that stay alive longest are the ones
allowed: the filter never leaves an agent with nothing to do.

Used to mask a learner's policy (``TrainConfig.action_filter``), in the spirit of the action
filters that the Pommerman follow-ups of the PI-A3C authors put in front of their networks.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from .rule_based import (MOVES, BombView, Danger, View, danger, outlook, read_observation,
                                shift)
from ..constants import LAY_BOMB, NEW_BOMB_LIFE, NUM_ACTIONS, STOP

__all__ = ["safe_actions", "safe_actions_of_view"]


def safe_actions(observation: dict[str, Any]) -> np.ndarray:
    """``[6]`` bool: which actions are safe for the observing agent (see the module doc)."""
    return safe_actions_of_view(read_observation(observation), bool(observation["can_kick"]))


def safe_actions_of_view(v: View, can_kick: bool = False) -> np.ndarray:
    """`safe_actions` for an already parsed observation.

    A move into a bomb is a stay for an agent that cannot kick; one that can would kick it
    and step onto the bomb's cell, which this model does not plan, so for it that move is
    counted unsafe. A move into flames that still burn next step is deadly."""
    on_bomb = any(b.cell == v.pos for b in v.bombs)
    bomb_cells = 0
    for b in v.bombs:
        bomb_cells |= 1 << b.cell
    flame_cells = 0
    for cell, _ in v.flames:
        flame_cells |= 1 << cell
    d: Danger | None = danger(v) if (v.bombs or v.flames) else None
    if d is not None:
        flame_cells &= ~d.opened[1]  # flames that die out before the move are passable
    free = v.m.full & ~v.blocked
    survives = np.zeros(NUM_ACTIONS, dtype=bool)
    lasts = np.zeros(NUM_ACTIONS, dtype=np.int64)
    stays: list[int] = []
    for a in MOVES:
        target = shift(1 << v.pos, a, v.m) if a != STOP else 1 << v.pos
        if a != STOP and not target & (free | (d.opened[1] if d is not None else 0)):
            if target & flame_cells or (target & bomb_cells and can_kick):
                continue  # deadly, or a kick this model does not plan: unsafe
            stays.append(a)  # edge, wall, wood, agent, bomb (no kick): the agent stays
            continue
        if d is None:  # nothing burns or will burn
            survives[a], lasts[a] = True, 1 << 30
            continue
        look = outlook(v, d, a, on_bomb=on_bomb)
        if look is not None:
            survives[a], lasts[a] = look.survives, look.lasts
    for a in stays:
        survives[a], lasts[a] = survives[STOP], lasts[STOP]
    if v.ammo > 0 and not on_bomb:
        after = danger(v, BombView(v.pos, NEW_BOMB_LIFE, v.strength, 0))
        look = outlook(v, after, STOP, stay_only=True, on_bomb=True)
        if look is not None:
            survives[LAY_BOMB], lasts[LAY_BOMB] = look.survives, look.lasts
    else:  # no bomb to lay (or one is here already): the action is a stay
        survives[LAY_BOMB], lasts[LAY_BOMB] = survives[STOP], lasts[STOP]
    if survives.any():
        return survives
    return lasts == lasts.max()
