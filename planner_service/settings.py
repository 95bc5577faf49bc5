"""The planner's settings and results: what a search is asked (`MCTSConfig`) and what it
found (`SearchResult`), and the one list of rollout policies and engines.

Both engines (`mcts`, the Python search over `env.step`, and `jit_search`, the compiled
one), the planner service's wire format and the workers' config read them from here, so
neither engine imports the other for its types."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Callable, Sequence

import numpy as np

ROLLOUT_POLICIES = ("random", "policy", "rule-based", "safe")
TIE_BREAKS = ("lowest", "random")
"""How `choose_action` breaks a tie between root actions equal in visits and value."""
ENGINES = ("auto", "jit", "python")
COMPILED_POLICIES = ("random", "rule-based", "safe")
"""The rollout policies the compiled search (`jit_search`) runs on its own; ``policy`` runs
compiled too (`jit_policy`), around the network that a caller passes as ``policy_fn``."""

PolicyFn = Callable[[np.ndarray], np.ndarray]
"""``policy_fn(features [B, 28, n, n] float32) -> probs [B, 6]`` (the actor network)."""
ValueFn = Callable[[np.ndarray], np.ndarray]
"""``value_fn(features [B, 28, n, n] float32) -> values [B]`` (the critic: the learner's
expected discounted return from each state)."""


@dataclass(frozen=True)
class MCTSConfig:
    """Settings of one search. Frozen: build a new one with `dataclasses.replace`."""

    rollouts: int = 75
    """Simulations per move (the paper uses 75 and 150). Ignored when ``budget_ms`` is set."""
    budget_ms: float | None = None
    """Time budget per move in milliseconds; when set it replaces the fixed rollout count."""
    depth: int = 10
    """Steps of each rollout after the expanded node. 10 covers a whole bomb fuse (a bomb
    laid at the leaf explodes 9 steps later, its flames last 2 more) with less rollout noise
    than 20 (see docs/planner.md)."""
    c: float = math.sqrt(2)
    """UCB exploration constant."""
    rollout_policy: str = "random"
    """``random`` (the paper), ``policy`` (PI-A3C-NN: our agent follows the injected
    ``policy_fn``, opponents random), ``rule-based`` (every agent is the rule-based agent)
    or ``safe`` (every agent uniform over the actions that keep an escape,
    `env.agents.safety.safe_actions`)."""
    discount: float = 0.95
    """Per-step discount of the terminal reward between a node and the event."""
    seed: int | None = None
    """Seed used when `search` is given neither a generator nor a seed."""
    policy_batch: int = 8
    """Rollouts run in lockstep per network call with ``rollout_policy='policy'``."""
    engine: str = "auto"
    """``jit``: the compiled search (`jit_search`; `jit_policy` for ``policy`` rollouts,
    whose network calls stay in Python); ``python``: `mcts`'s search over `env.step`;
    ``auto``: jit unless ``leaf_value`` (the critic's leaves run in the Python engine only).
    Both run the same algorithm; the compiled one is about 10x faster (more with
    ``policy`` rollouts: docs/benchmarks.md)."""
    hot_rollouts: int | None = None
    """Not in the paper (its footnote's suggestion): simulations per move when a bomb, a
    flame or a living opponent is within ``hot_radius`` cells (Manhattan) of the agent,
    where a move can decide the game; ``rollouts`` elsewhere. None: ``rollouts`` always.
    Ignored when ``budget_ms`` is set."""
    hot_radius: int = 3
    """How near (Manhattan cells) a bomb, flame or opponent makes a state hot."""
    leaf_value: bool = False
    """Named variant, not in the paper (AlphaZero's leaf evaluation): a rollout that reaches
    the depth limit with nothing decided is worth the critic's value of the state it
    reached (a ``value_fn`` given to `search`: the learner's own critic in a demonstrator)
    instead of 0, discounted like an outcome at that step. Where the outcome lies beyond
    any affordable rollout (mini's diagonal starts against Static), it is what tells the
    actions apart. Needs the Python engine, which then runs simulations in waves of
    ``policy_batch`` with one critic call per wave."""
    leaf_progress: float = 0.0
    """Named variant, not in the paper: a rollout that reaches the depth limit with nothing
    decided is worth ``leaf_progress`` times how much nearer the nearest enemy our agent's
    position where the rollout began is, over the board the rollout left, than the root was
    (a path through wood costing more; a kill that did not end the game adds the weight;
    `planner_service.progress`), instead of 0. A hand-made, compiled stand-in for
    ``leaf_value`` where no outcome lies within reach (Static waits; mini's diagonal
    starts). 0: off (the paper). In [0, 1]. Both engines."""
    tie_break: str = "lowest"
    """Among the most visited root actions of equal value: the ``lowest`` action index (Stop
    first: what the search always did, and why Stop led its choices in quiet states, where
    every value is 0) or one drawn at ``random`` (named variant). `choose_action`."""

    def __post_init__(self) -> None:
        if not isinstance(self.rollouts, int) or self.rollouts < 1:
            raise ValueError(f"rollouts must be an int >= 1, got {self.rollouts!r}")
        if self.budget_ms is not None and not (self.budget_ms > 0 and math.isfinite(self.budget_ms)):
            raise ValueError(f"budget_ms must be a positive number or None, got {self.budget_ms!r}")
        if not isinstance(self.depth, int) or self.depth < 0:
            raise ValueError(f"depth must be an int >= 0, got {self.depth!r}")
        if not (self.c >= 0 and math.isfinite(self.c)):
            raise ValueError(f"c must be a finite number >= 0, got {self.c!r}")
        if self.rollout_policy not in ROLLOUT_POLICIES:
            raise ValueError(f"rollout_policy must be one of {ROLLOUT_POLICIES}, "
                             f"got {self.rollout_policy!r}")
        if not 0 < self.discount <= 1:
            raise ValueError(f"discount must be in (0, 1], got {self.discount!r}")
        if not isinstance(self.policy_batch, int) or self.policy_batch < 1:
            raise ValueError(f"policy_batch must be an int >= 1, got {self.policy_batch!r}")
        if self.tie_break not in TIE_BREAKS:
            raise ValueError(f"tie_break must be one of {TIE_BREAKS}, got {self.tie_break!r}")
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {self.engine!r}")
        if self.hot_rollouts is not None and (not isinstance(self.hot_rollouts, int)
                                              or isinstance(self.hot_rollouts, bool)
                                              or self.hot_rollouts < 1):
            raise ValueError(f"hot_rollouts must be an int >= 1 or None, got "
                             f"{self.hot_rollouts!r}")
        if not isinstance(self.hot_radius, int) or self.hot_radius < 0:
            raise ValueError(f"hot_radius must be an int >= 0, got {self.hot_radius!r}")
        weight = self.leaf_progress
        if not (isinstance(weight, (int, float)) and not isinstance(weight, bool)
                and 0 <= weight <= 1):
            raise ValueError(f"leaf_progress must be a number in [0, 1], got {weight!r}")
        if self.leaf_progress > 0 and self.leaf_value:
            raise ValueError("leaf_progress and leaf_value both value the depth limit's leaves: "
                             "choose one")
        if self.engine == "jit" and self.leaf_value:
            raise ValueError("engine 'jit' has no leaf value (the critic is a network): use "
                             "engine 'auto' or 'python'")

    @property
    def compiled(self) -> bool:
        """Whether `search` runs the compiled search for these settings."""
        return self.engine == "jit" or (self.engine == "auto" and not self.leaf_value)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


@dataclass(frozen=True)
class SearchResult:
    """What one search found. ``visits``/``q_values`` are indexed by action (0..5); an action
    never expanded (not distinct from Stop, or no time) has 0 visits and Q 0.0."""

    action: int
    visits: tuple[int, ...]
    q_values: tuple[float, ...]
    simulated_steps: int
    """Calls of `env.step` this search made (tree walks that missed the memo, and rollouts)."""
    simulations: int = 0
    elapsed_s: float = 0.0
    truncated: bool = False
    """True when ``stop_at`` ended a rollout-count search before all its simulations."""
    tree_nodes: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SearchResult:
        return cls(action=int(d["action"]), visits=tuple(int(v) for v in d["visits"]),
                   q_values=tuple(float(q) for q in d["q_values"]),
                   simulated_steps=int(d["simulated_steps"]),
                   simulations=int(d.get("simulations", 0)),
                   elapsed_s=float(d.get("elapsed_s", 0.0)),
                   truncated=bool(d.get("truncated", False)),
                   tree_nodes=int(d.get("tree_nodes", 0)))


def choose_action(visits: Sequence[int], q_values: Sequence[float], tie_break: str = "lowest",
                  draw: Callable[[int], int] | None = None) -> int:
    """The action a search plays: the most visited root action; among those, the highest Q;
    among those, the lowest index (``tie_break`` "lowest") or ``draw(k)``'s pick of the
    ``k`` tied ones (``"random"``; ``draw`` returns an int in [0, k)). With no visits at all
    every action ties (Stop, or a draw among the six)."""
    top = max(visits)
    best = [a for a in range(len(visits)) if visits[a] == top]
    q_top = max(q_values[a] for a in best)
    best = [a for a in best if q_values[a] >= q_top - 1e-12]
    if tie_break == "lowest" or len(best) == 1:
        return best[0]
    if draw is None:
        raise ValueError("tie_break 'random' needs a draw")
    return best[draw(len(best))]


GATES = ("none", "margin", "q-gap")
"""Tests of whether one search was decisive (`decisive`)."""


def decisive(result: SearchResult, gate: str, threshold: float) -> bool:
    """Whether a search's choice is decisive by ``gate``: ``margin``, the chosen action's
    visits lead every other action's by ``threshold`` of all visits; ``q-gap``, its Q leads
    every other visited action's by ``threshold``. A choice with no visited alternative (one
    distinct action) is decisive; ``none`` calls every choice decisive. Used by the
    imitation gate (`workers`) and by a planner that falls back on an agent where its search
    is not decisive (`MCTSConfig.fallback`)."""
    if gate == "none":
        return True
    visits = result.visits
    a = int(result.action)
    others = [b for b in range(len(visits)) if b != a and visits[b] > 0]
    if not others:
        return True
    if gate == "margin":
        return (visits[a] - max(visits[b] for b in others)) / sum(visits) >= threshold - 1e-12
    if gate == "q-gap":
        q = result.q_values
        return q[a] - max(q[b] for b in others) >= threshold - 1e-12
    raise ValueError(f"unknown imitation gate {gate!r}")
