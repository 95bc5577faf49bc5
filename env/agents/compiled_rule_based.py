"""``rule-based``: the rule-based agent compiled (`env.compiled.rule_based`), the agent the
game's specs name; ``rule-based-py`` (`env.agents.rule_based`) is the readable reference it
matches action for action from the same seed (`tests/test_rule_based_twin.py`)."""
from __future__ import annotations

from typing import Any

import numpy as np

from ..compiled.kernel import layout
from ..compiled.rule_based import (MEM_COUNT, MEM_ENEMIES, MEM_LEN, MEM_RNG, MEM_VIEW,
                                   MEM_WARINESS, board_masks, decide_cells, decide_packed,
                                   neighbors, new_memory, new_scratch, warm_up)
from ..config import GameConfig
from ..constants import AGENT0, AGENT_DUMMY
from .base import Agent
from .rule_based import WARINESS, parse_wariness, stream_seed


class CompiledRuleBasedAgent(Agent):
    """``rule-based``: `RuleBasedAgent`'s decisions, compiled. ``act(observation)`` reads
    the observation dict as the reference does; ``act_packed(s)`` reads the kernel's packed
    state directly (kernel games), seeing what this agent's observation would show."""

    name = "rule-based"

    def __init__(self, seed: int | None = None, wariness: int = WARINESS) -> None:
        super().__init__(seed)
        if wariness < 0:
            raise ValueError(f"wariness must be >= 0, got {wariness}")
        self.wariness = wariness
        # The same first state as `RuleBasedAgent`'s stream for the same seed.
        self._stream = stream_seed(self.rng)
        self.memory = np.zeros(MEM_LEN, dtype=np.int64)
        self.memory[MEM_WARINESS] = wariness
        self.memory[MEM_RNG] = np.array([self._stream], dtype=np.uint64).view(np.int64)[0]
        self.memory[MEM_VIEW] = -1
        self._n = -1
        self._packed_args: tuple | None = None

    def init_agent(self, agent_id: int, config: GameConfig) -> None:
        super().init_agent(agent_id, config)
        # Keep the stream where it is (a new game does not reseed), set who it is.
        stream = int(self.memory[MEM_RNG:MEM_RNG + 1].view(np.uint64)[0])
        history = self.memory[MEM_COUNT:].copy()
        new_memory(agent_id, config, self.wariness, stream, self.memory)
        self.memory[MEM_COUNT:] = history
        self._use_board(config.board_size)
        self._packed_args = (layout(config).cfg, self._nb, self._masks)
        warm_up(config)

    @property
    def packed_args(self) -> tuple[np.ndarray, ...]:
        """``(cfg, neighbours, masks, int scratch, bit scratch)``: the arguments
        `decide_packed` and `decide_seats` take besides the state and the memory (after
        `init_agent`)."""
        if self._packed_args is None:
            raise RuntimeError("packed_args needs init_agent(agent_id, config) first")
        return (*self._packed_args, self._ints, self._bits)

    def _use_board(self, n: int) -> None:
        if n != self._n:
            self._n = n
            self._masks = board_masks(n)
            self._nb = neighbors(n)
            self._ints, self._bits = new_scratch(n, self.wariness)

    def reset(self) -> None:
        self.memory[MEM_COUNT] = 0

    def act(self, observation: dict[str, Any], state=None) -> int:
        board = observation["board"]
        n = board.shape[0]
        self._use_board(n)
        enemy_ids = 0
        for e in observation["enemies"]:
            code = int(e)
            if code != AGENT_DUMMY:
                enemy_ids |= 1 << (code - AGENT0)
        mem = self.memory
        mem[MEM_ENEMIES] = enemy_ids
        r, c = observation["position"]
        action = decide_cells(self._masks, self._nb, board.ravel(),
                              observation["bomb_life"].ravel(),
                              observation["bomb_blast_strength"].ravel(),
                              observation["bomb_moving_direction"].ravel(),
                              observation["flame_life"].ravel(), int(r) * n + int(c),
                              int(observation["ammo"]), int(observation["blast_strength"]), mem,
                              self._ints, self._bits)
        if action < 0:
            raise ValueError("observation holds a bomb life outside 1..10 or a moving "
                             "direction outside 0..4")
        return int(action)

    def act_packed(self, s: np.ndarray) -> int:
        """The action on packed state ``s`` of the game given to `init_agent`."""
        if self._packed_args is None:
            raise RuntimeError("act_packed needs init_agent(agent_id, config) first")
        cfg, nb, m = self._packed_args
        return decide_packed(cfg, nb, m, s, self.memory, self._ints, self._bits)


def compiled_rule_based_factory(argument: str | None,
                                seed: int | None) -> CompiledRuleBasedAgent:
    """``make_agent`` factory: ``"rule-based"`` or ``"rule-based:N"`` with wariness N."""
    return CompiledRuleBasedAgent(seed, wariness=parse_wariness(argument, "rule-based"))
