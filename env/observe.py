"""Per-agent observation dicts with the reference's keys, meanings, shapes and dtypes
(``env.get_observations()`` of playground v0), fog included for partially observable configs."""
from __future__ import annotations

from typing import Any

import numpy as np

from .constants import AGENT0, FOG, Item
from .state import State

GAME_ENV = "pommerman.envs.v0:Pomme"


def _teammate_and_enemies(state: State, agent_id: int) -> tuple[Item, list[Item]]:
    cfg = state.config
    team = cfg.team_of(agent_id)
    mates = [i for i in team if i != agent_id]
    teammate = Item(AGENT0 + mates[0]) if mates else Item.AgentDummy
    enemies = [Item(AGENT0 + a.id) for a in state.agents if a.id not in team]
    if mates:
        # The reference lists AgentDummy as a third "enemy" in team games.
        enemies.append(Item.AgentDummy)
    return teammate, enemies


def in_view(state: State, agent_id: int, cell: int) -> bool:
    """Whether ``cell`` is inside the agent's view window (always true with full view)."""
    v = state.config.view_size
    if v is None:
        return True
    n = state.config.board_size
    ar, ac = divmod(state.agents[agent_id].position, n)
    r, c = divmod(cell, n)
    return abs(r - ar) <= v and abs(c - ac) <= v


def observe(state: State, agent_id: int) -> dict[str, Any]:
    """The observation of one agent (dead agents get one too, as in the reference)."""
    cfg = state.config
    n = cfg.board_size
    agent = state.agents[agent_id]
    board = np.frombuffer(state.board, dtype=np.uint8).reshape(n, n).copy()
    strength = np.zeros((n, n))
    life = np.zeros((n, n))
    direction = np.zeros((n, n))
    flame_life = np.zeros((n, n))
    partial = cfg.view_size is not None
    if partial:
        v = cfg.view_size
        r, c = divmod(agent.position, n)
        visible = np.zeros((n, n), dtype=bool)
        visible[max(0, r - v):r + v + 1, max(0, c - v):c + v + 1] = True
        board[~visible] = FOG
    for b in state.bombs:
        if partial and not in_view(state, agent_id, b.position):
            continue
        br, bc = divmod(b.position, n)
        strength[br, bc] = b.blast_strength
        life[br, bc] = b.life
        direction[br, bc] = b.moving_direction
    for f in state.flames:
        if partial and not in_view(state, agent_id, f.position):
            continue
        # The observation shows life + 1 (3, 2, 1): the reference removes a flame before
        # ticking it. Later flames on a cell overwrite earlier ones, as in the reference.
        flame_life[divmod(f.position, n)] = f.life + 1
    teammate, enemies = _teammate_and_enemies(state, agent_id)
    r, c = divmod(agent.position, n)
    return {
        "alive": [AGENT0 + a.id for a in state.agents if a.alive],
        "board": board,
        "bomb_blast_strength": strength,
        "bomb_life": life,
        "bomb_moving_direction": direction,
        "flame_life": flame_life,
        "game_type": int(cfg.game_type),
        "game_env": GAME_ENV,
        "position": (np.int64(r), np.int64(c)),
        "blast_strength": agent.blast_strength,
        "can_kick": agent.can_kick,
        "teammate": teammate,
        "ammo": agent.ammo,
        "enemies": enemies,
        "step_count": state.step_count,
    }


def observe_all(state: State) -> list[dict[str, Any]]:
    return [observe(state, a.id) for a in state.agents]
