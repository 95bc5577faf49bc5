"""Agents written the way the public playground's agents are (not importing this project):
``act(obs, action_space)``, ``init_agent(id_, game_type)``, ``episode_end(reward)``,
``shutdown()``. The
tests load them as ``playground:playground_style_agents.CLASS``."""
from __future__ import annotations

import numpy as np

STOP, UP, DOWN, LEFT, RIGHT, BOMB = range(6)
PASSAGE, RIGID, WOOD, BOMB_ITEM, FLAMES, FOG = range(6)
POWERUPS = (6, 7, 8)
DELTAS = {UP: (-1, 0), DOWN: (1, 0), LEFT: (0, -1), RIGHT: (0, 1)}


class Recorder:
    """Keeps everything the game told it, for the tests to compare."""

    instances: list["Recorder"] = []

    def __init__(self, character=None):
        self.init_calls = []
        self.observations = []
        self.rewards = []
        self.shutdowns = 0
        Recorder.instances.append(self)

    def init_agent(self, id_, game_type):
        self.init_calls.append((id_, game_type))

    def act(self, obs, action_space):
        self.observations.append(obs)
        return action_space.sample()

    def episode_end(self, reward):
        self.rewards.append(reward)

    def shutdown(self):
        self.shutdowns += 1


class WanderBomber:
    """A small heuristic in the playground style: lays a bomb next to wood or an enemy when
    it has ammo and then runs off its bomb's row and column, and otherwise walks to a free
    neighbouring cell that no bomb's cross covers. Reads the fields a playground agent reads:
    board, position, ammo, blast_strength, bomb_life, bomb_blast_strength, flame_life,
    enemies (``.value``), teammate (``.value``) and game_type."""

    def __init__(self, character=None):
        self.my_id = None
        self.game_type = None
        self.escaping = 0
        self.last_reward = None

    def init_agent(self, id_, game_type):
        self.my_id = id_
        self.game_type = game_type

    def _free(self, board, r, c):
        n = board.shape[0]
        return 0 <= r < n and 0 <= c < n and board[r, c] in (PASSAGE, *POWERUPS)

    def _threatened(self, obs, r, c):
        strength, life = obs["bomb_blast_strength"], obs["bomb_life"]
        for br, bc in zip(*np.nonzero(life)):
            reach = int(strength[br, bc]) - 1
            if (br == r and abs(bc - c) <= reach) or (bc == c and abs(br - r) <= reach):
                return True
        return obs["flame_life"][r, c] > 0

    def act(self, obs, action_space):
        board = obs["board"]
        r, c = (int(v) for v in obs["position"])
        enemies = {e.value for e in obs["enemies"]}
        mate = obs["teammate"].value
        near = [board[r + dr, c + dc] for dr, dc in DELTAS.values()
                if 0 <= r + dr < board.shape[0] and 0 <= c + dc < board.shape[1]]
        safe = [a for a, (dr, dc) in DELTAS.items()
                if self._free(board, r + dr, c + dc) and not self._threatened(obs, r + dr, c + dc)]
        if self._threatened(obs, r, c):
            if safe:
                return safe[action_space.sample() % len(safe)]
            free = [a for a, (dr, dc) in DELTAS.items() if self._free(board, r + dr, c + dc)]
            return free[0] if free else STOP
        if obs["ammo"] > 0 and safe and any(v == WOOD or (v in enemies and v != mate)
                                            for v in near):
            return BOMB
        if safe:
            return safe[action_space.sample() % len(safe)]
        return STOP

    def episode_end(self, reward):
        self.last_reward = reward


class NeedsArguments:
    def __init__(self, required):
        self.required = required

    def act(self, obs, action_space):
        return 0


class AnswersWithAnEnum:
    """Returns a member of an Enum as the playground's constants.Action is."""

    def act(self, obs, action_space):
        import enum

        class Action(enum.Enum):
            Stop = 0
            Bomb = 5

        return Action.Bomb


class AnswersTwice:
    def act(self, obs, action_space):
        return [0, 1, 2]


class GlobalRandomWalker:
    """Draws from Python's global ``random`` and numpy's global generator, as many
    playground agents do (the playground's own RandomAgent samples its action space)."""

    def act(self, obs, action_space):
        import random

        if random.random() < 0.1:
            return BOMB
        return int(np.random.randint(0, 5))
