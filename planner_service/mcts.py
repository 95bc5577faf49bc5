"""Shallow UCT (Kocsis and Szepesvari) over the simulator's pure `env.step`.

The paper's demonstrator (sections 2.2 and 4.1): a fixed number of simulations per move, each
one selection by UCB, expansion of one node, a depth-limited rollout in which every agent is
simulated (uniformly random by default) and back-propagation of the rollout's reward.

Design choices (see ``docs/planner.md`` for the longer argument):

* **Open-loop tree over our own actions.** A node is a sequence of *our* actions from the
  root; the opponents' actions are sampled afresh from the opponent model at every
  simulation, so a node's Q is the expected return of that action sequence against that
  stochastic model. Because `step` is deterministic given the joint action, each node
  memoizes the state reached for a given (parent state, joint action), so re-walking the
  tree costs a dictionary lookup rather than a step whenever the same opponent move recurs.
* **Value**: -1 as soon as our agent dies (whoever's bomb), +1 when it is the winner (the
  sole survivor; the winning team in team games), 0 when the rollout ends otherwise (depth
  reached, tie or time-out). It is discounted by ``discount`` per step between the node and
  the event, so a death seen 15 random steps into a rollout (often the rollout policy's own
  blunder, not the root decision's fault) weighs less than an imminent one.
* **Distinct actions only**: a move into a wall or off the board and a bomb without ammo (or
  on a bomb) do exactly what Stop does, so they are not expanded; their visits stay 0.
"""
from __future__ import annotations

import functools
import math
import random
import time
from dataclasses import replace
from typing import Sequence

import numpy as np

from env.constants import LAY_BOMB, NUM_ACTIONS, RIGID, STOP, WOOD
from env.rules import neighbors, step
from env.state import State

from .progress import enemies_of, root_costs, state_progress
from .settings import (COMPILED_POLICIES, ENGINES, ROLLOUT_POLICIES, MCTSConfig, PolicyFn,
                       SearchResult, ValueFn, choose_action)


# ----------------------------------------------------------------------------------------
# The tree


class Node:
    """One node: statistics of reaching it, children by our action, and the memo of states
    reached through it keyed by ``(id(parent state), joint action)``."""

    __slots__ = ("visits", "value", "children", "memo")

    def __init__(self) -> None:
        self.visits = 0
        self.value = 0.0
        self.children: list[Node | None] = [None] * NUM_ACTIONS
        self.memo: dict = {}

    @property
    def q(self) -> float:
        return self.value / self.visits if self.visits else 0.0


def ucb(q: float, log_parent_visits: float, child_visits: int, c: float) -> float:
    """``Q(s,a) + C * sqrt(ln n(s) / n(s'))``, given ``ln n(s)`` (computed once per node by
    `select_child`); an unvisited child scores infinity."""
    if child_visits == 0:
        return math.inf
    return q + c * math.sqrt(log_parent_visits / child_visits)


def select_child(node: Node, actions: Sequence[int], c: float) -> int:
    """The action among ``actions`` whose child has the largest `ucb` (an unvisited child
    first; ties: lowest action)."""
    log_n = math.log(node.visits) if node.visits > 0 else 0.0
    best, best_score = -1, -math.inf
    children = node.children
    for a in actions:
        child = children[a]
        if child is None or child.visits == 0:
            return a
        score = ucb(child.value / child.visits, log_n, child.visits, c)
        if score > best_score:
            best, best_score = a, score
    return best


def distinct_actions(state: State, agent_id: int) -> list[int]:
    """The actions of ``agent_id`` whose effect can differ from Stop: moves onto the board
    and not into rigid or wood (bombs, flames and power-ups are allowed targets), and Bomb
    with ammo and no bomb already on the cell. Stop is always first."""
    agent = state.agents[agent_id]
    pos = agent.position
    board = state.board
    nb = neighbors(state.config.board_size)[pos]
    actions = [STOP]
    for direction in (1, 2, 3, 4):
        target = nb[direction]
        if target >= 0 and board[target] != RIGID and board[target] != WOOD:
            actions.append(direction)
    if agent.ammo > 0 and all(b.position != pos for b in state.bombs):
        actions.append(LAY_BOMB)
    return actions


def _terminal_value(result, agent_id: int) -> float | None:
    """-1 if our agent died, +1 if the game ended with it winning, 0 if it ended otherwise,
    None while the game goes on with our agent alive."""
    if not result.state.agents[agent_id].alive:
        return -1.0
    if result.done:
        return 1.0 if result.rewards[agent_id] == 1 else 0.0
    return None


# ----------------------------------------------------------------------------------------
# Opponent models and rollout policies. Each simulation gets a fresh `_Actors` that picks
# the actions of every agent it controls, along the tree path and in the rollout.


class _RandomActors:
    """Uniform random actions for every agent (the paper's unbiased rollouts)."""

    __slots__ = ("rand", "num")

    def __init__(self, rand: random.Random, num_agents: int) -> None:
        self.rand = rand.random
        self.num = num_agents

    def actions(self, state: State) -> list[int]:
        r = self.rand
        return [int(r() * 6) for _ in range(self.num)]


class _RuleBasedActors:
    """Every agent is a fresh rule-based agent (the readable one, ``rule-based-py``: this
    engine is the reference) for the length of one simulation (its memory of the episode
    starts at the node the simulation starts from), acting on its own observation."""

    def __init__(self, rand: random.Random, state: State) -> None:
        from env.agents.rule_based import RuleBasedAgent

        self.agents = []
        for a in state.agents:
            agent = RuleBasedAgent(seed=rand.getrandbits(32))
            agent.init_agent(a.id, state.config)
            self.agents.append(agent)

    def actions(self, state: State) -> list[int]:
        from env.observe import observe

        return [agent.act(observe(state, a.id)) if a.alive else STOP
                for a, agent in zip(state.agents, self.agents)]


class _SafeActors:
    """Every agent uniform over the actions that keep an escape (`env.agents.safety`)."""

    def __init__(self, rand: random.Random) -> None:
        self.rand = rand.random

    def actions(self, state: State) -> list[int]:
        from env.observe import observe
        from env.agents.safety import safe_actions

        out = []
        for a in state.agents:
            if not a.alive:
                out.append(STOP)
                continue
            allowed = np.flatnonzero(safe_actions(observe(state, a.id)))
            out.append(int(allowed[int(self.rand() * len(allowed))]))
        return out


class _Search:
    """The state of one search; `run` does the work. Not reused across moves."""

    def __init__(self, root_state: State, agent_id: int, config: MCTSConfig,
                 rand: random.Random, policy_fn: PolicyFn | None,
                 value_fn: ValueFn | None = None) -> None:
        if config.rollout_policy == "policy" and policy_fn is None:
            raise ValueError("rollout_policy 'policy' needs a policy_fn")
        if config.leaf_value and value_fn is None:
            raise ValueError("leaf_value needs a value_fn (the critic)")
        self.value_fn = value_fn
        self.root_state = root_state
        self.me = agent_id
        self.cfg = config
        self.rand = rand
        self.policy_fn = policy_fn
        self.root = Node()
        self.steps = 0
        self.simulations = 0
        self.nodes = 1
        self.num_agents = len(root_state.agents)
        self._encoder = None
        self._feature_buf: np.ndarray | None = None
        self._policy_cache: dict = {}
        self._powers = [config.discount ** k for k in range(256)]
        self._progress_root: tuple[np.ndarray, np.ndarray] | None = None
        self._enemies = enemies_of(root_state, agent_id)
        self._progress_dist = np.zeros(root_state.config.board_size ** 2, dtype=np.int64)

    # -- one simulation: walk the tree, expand one node ---------------------------------

    def _actors(self):
        if self.cfg.rollout_policy == "rule-based":
            return _RuleBasedActors(self.rand, self.root_state)
        if self.cfg.rollout_policy == "safe":
            return _SafeActors(self.rand)
        return _RandomActors(self.rand, self.num_agents)

    def _descend(self, actors) -> tuple[list[Node], State, float | None, int]:
        """Select and expand. Returns (path, leaf state, terminal value or None, steps from
        the root to the leaf). Visits are counted here (before the value is known) so that
        lockstep waves of simulations spread over the tree (a virtual visit)."""
        node = self.root
        state = self.root_state
        me = self.me
        path = [node]
        node.visits += 1
        t = 0
        while True:
            legal = distinct_actions(state, me)
            children = node.children
            untried = [a for a in legal if children[a] is None]
            if untried:
                action = untried[int(self.rand.random() * len(untried))]
                child = Node()
                children[action] = child
                self.nodes += 1
                expanded = True
            else:
                action = select_child(node, legal, self.cfg.c)
                child = children[action]
                expanded = False
            joint = actors.actions(state)
            joint[me] = action
            key = (id(state), tuple(joint))
            result = child.memo.get(key)
            if result is None:
                result = step(state, joint)
                self.steps += 1
                child.memo[key] = result
            child.visits += 1
            path.append(child)
            t += 1
            value = _terminal_value(result, me)
            state = result.state
            if value is not None or expanded:
                return path, state, value, t
            node = child

    def _progress(self, end: State, start: State) -> float:
        """The progress value of a rollout from ``start`` left undecided at ``end``
        (`MCTSConfig.leaf_progress`), by the function the compiled search calls
        (`planner_service.progress`)."""
        if self._progress_root is None:  # the root's costs, once per search
            self._progress_root = root_costs(self.root_state, self.me, self._enemies,
                                             self._progress_dist)
        return state_progress(end, start, self.me, self._enemies, self._progress_root,
                              self.cfg.leaf_progress, self._progress_dist)

    def _rollout(self, state: State, actors) -> tuple[float, int]:
        """Play up to ``depth`` steps; returns (value, steps until the event or the end)."""
        value, k, end = self._rollout_to(state, actors)
        return (self._undecided(end, state) if value is None else value), k

    def _undecided(self, end: State, start: State) -> float:
        """The value of a rollout from ``start`` that reached the depth limit at ``end``
        undecided: 0 (the paper), or its progress (`MCTSConfig.leaf_progress`)."""
        return self._progress(end, start) if self.cfg.leaf_progress > 0 else 0.0

    def _rollout_to(self, state: State, actors) -> tuple[float | None, int, State]:
        """Play up to ``depth`` steps; returns (the event's value, or None when the depth
        limit came first; the steps played; the state reached)."""
        me = self.me
        for k in range(1, self.cfg.depth + 1):
            result = step(state, actors.actions(state))
            self.steps += 1
            value = _terminal_value(result, me)
            if value is not None:
                return value, k, result.state
            state = result.state
        return None, self.cfg.depth, state

    def _backup(self, path: list[Node], value: float, t_event: int) -> None:
        """Node ``path[d]`` gets the value discounted over the ``t_event - d`` steps between
        it and the event (visits were already counted on the way down)."""
        if value == 0.0:
            return
        powers = self._powers
        discount = self.cfg.discount
        for d, node in enumerate(path):
            gap = t_event - d
            node.value += value * (powers[gap] if gap < 256 else discount ** gap)

    # -- the policy rollouts (PI-A3C-NN): our agent follows the network -----------------

    def _policy_probs(self, states: list[State]) -> list[np.ndarray]:
        """The network's action probabilities for our agent in each state, one batched call
        for the states not seen before in this search."""
        if self._encoder is None:
            from env.features import FeatureEncoder

            self._encoder = FeatureEncoder(self.root_state.config, self.me)

        keys = [(s.board, s.agents, s.bombs, s.flames) for s in states]
        todo = [i for i, k in enumerate(keys) if k not in self._policy_cache]
        if todo:
            n = self.root_state.config.board_size
            if self._feature_buf is None or len(self._feature_buf) < len(todo):
                self._feature_buf = np.zeros((max(len(todo), self.cfg.policy_batch), 28, n, n),
                                             np.float32)
            batch = self._feature_buf[:len(todo)]
            for row, i in enumerate(todo):
                self._encode(states[i], batch[row])
            probs = np.asarray(self.policy_fn(batch), dtype=np.float64)
            if probs.shape != (len(todo), NUM_ACTIONS):
                raise ValueError(f"policy_fn returned shape {probs.shape}, "
                                 f"expected {(len(todo), NUM_ACTIONS)}")
            for row, i in enumerate(todo):
                p = np.clip(probs[row], 0.0, None)
                total = p.sum()
                p = p / total if total > 0 else np.full(NUM_ACTIONS, 1.0 / NUM_ACTIONS)
                self._policy_cache[keys[i]] = np.cumsum(p)
        return [self._policy_cache[k] for k in keys]

    def _encode(self, state: State, out: np.ndarray) -> None:
        """The 28 planes of our agent's observation, with every agent's true abilities (the
        planner knows the state, so no tracking from an episode's observations is needed)."""
        self._encoder.encode_state(state, out=out)

    def _policy_rollouts(self, starts: list[State]) -> list[tuple[float, int]]:
        """Run one rollout from each start in lockstep, one network call per step."""
        return [((self._undecided(end, start) if v is None else v), k)
                for (v, k, end), start in zip(self._policy_rollouts_to(starts), starts)]

    def _policy_rollouts_to(self, starts: list[State]
                            ) -> list[tuple[float | None, int, State]]:
        """`_policy_rollouts` with `_rollout_to`'s results (None: the depth limit)."""
        me, depth, r = self.me, self.cfg.depth, self.rand.random
        out: list[tuple[float | None, int, State] | None] = [None] * len(starts)
        live = list(range(len(starts)))
        states = list(starts)
        for k in range(1, depth + 1):
            if not live:
                break
            cdfs = self._policy_probs([states[i] for i in live])
            still = []
            for i, cdf in zip(live, cdfs):
                joint = [int(r() * 6) for _ in range(self.num_agents)]
                joint[me] = min(int(np.searchsorted(cdf, r() * cdf[-1], side="right")),
                                NUM_ACTIONS - 1)
                result = step(states[i], joint)
                self.steps += 1
                value = _terminal_value(result, me)
                states[i] = result.state
                if value is not None:
                    out[i] = (value, k, result.state)
                else:
                    still.append(i)
            live = still
        for i in live:
            out[i] = (None, depth, states[i])
        return out  # type: ignore[return-value]

    # -- the loop --------------------------------------------------------------------------

    def run(self, stop_at: float | None) -> bool:
        """Run the simulations; returns whether ``stop_at`` cut a rollout-count search."""
        cfg = self.cfg
        start = time.perf_counter()
        end = stop_at
        if cfg.budget_ms is not None:
            budget_end = start + cfg.budget_ms / 1000.0
            end = budget_end if end is None else min(end, budget_end)
        policy = cfg.rollout_policy == "policy"
        wave = cfg.policy_batch if policy or cfg.leaf_value else 1
        target = None if cfg.budget_ms is not None else cfg.rollouts
        truncated = False
        while target is None or self.simulations < target:
            if end is not None and self.simulations > 0 and time.perf_counter() >= end:
                truncated = target is not None
                break
            size = wave if target is None else min(wave, target - self.simulations)
            if cfg.leaf_value:
                self._valued_wave(size, policy)
            elif not policy:
                actors = self._actors()
                path, leaf, value, t = self._descend(actors)
                if value is None:
                    value, k = self._rollout(leaf, actors)
                    t += k
                self._backup(path, value, t)
            else:
                self._policy_wave(size)
            self.simulations += size
        return truncated

    def _valued_wave(self, size: int, policy: bool) -> None:
        """``size`` simulations whose rollouts that reach the depth limit are valued by the
        critic, all of them in one call (`MCTSConfig.leaf_value`)."""
        descents, ends = [], []
        for _ in range(size):
            actors = _RandomActors(self.rand, self.num_agents) if policy else self._actors()
            path, leaf, value, t = self._descend(actors)
            descents.append((path, t))
            ends.append((value, 0, leaf) if value is not None or policy
                        else self._rollout_to(leaf, actors))
        if policy:
            pending = [i for i, e in enumerate(ends) if e[0] is None]
            for i, end in zip(pending, self._policy_rollouts_to([ends[i][2] for i in pending])):
                ends[i] = end
        open_ = [i for i, (value, _, _) in enumerate(ends) if value is None]
        values = self._leaf_values([ends[i][2] for i in open_]) if open_ else []
        valued = dict(zip(open_, values))
        for i, ((path, t), (value, k, _)) in enumerate(zip(descents, ends)):
            self._backup(path, valued[i] if value is None else value, t + k)

    def _leaf_values(self, states: list[State]) -> list[float]:
        """The critic's value of each state for our agent (one batched call), clipped to the
        outcomes' range [-1, 1]."""
        if self._encoder is None:
            from env.features import FeatureEncoder

            self._encoder = FeatureEncoder(self.root_state.config, self.me)
        n = self.root_state.config.board_size
        batch = np.zeros((len(states), 28, n, n), np.float32)
        for row, state in enumerate(states):
            if state.agents[self.me].alive:
                self._encode(state, batch[row])
        values = np.asarray(self.value_fn(batch), dtype=np.float64).reshape(-1)
        if values.shape != (len(states),) or not np.isfinite(values).all():
            raise ValueError(f"value_fn returned {values.shape} values (finite: "
                             f"{bool(np.isfinite(values).all())}), expected {len(states)}")
        return [float(v) for v in np.clip(values, -1.0, 1.0)]

    def _policy_wave(self, size: int) -> None:
        descents = []
        for _ in range(size):
            descents.append(self._descend(_RandomActors(self.rand, self.num_agents)))
        pending = [i for i, d in enumerate(descents) if d[2] is None]
        finished = self._policy_rollouts([descents[i][1] for i in pending])
        outcome = {i: r for i, r in zip(pending, finished)}
        for i, (path, _, value, t) in enumerate(descents):
            if value is None:
                value, k = outcome[i]
                t += k
            self._backup(path, value, t)


def _as_random(rng: np.random.Generator | random.Random | int | None,
               config: MCTSConfig) -> random.Random:
    """One Python `random.Random` (fast scalar draws) derived from whatever the caller gave."""
    if isinstance(rng, random.Random):
        return rng
    if isinstance(rng, np.random.Generator):
        return random.Random(int(rng.integers(0, 2**63)))
    seed = config.seed if rng is None else rng
    return random.Random(int(np.random.default_rng(seed).integers(0, 2**63)))


def search(state: State, agent_id: int, config: MCTSConfig = MCTSConfig(),
           rng: np.random.Generator | random.Random | int | None = None,
           policy_fn: PolicyFn | None = None, *, stop_at: float | None = None,
           value_fn: ValueFn | None = None) -> SearchResult:
    """Plan one move for ``agent_id`` in ``state``.

    ``rng`` is a numpy Generator (advanced by one draw), a `random.Random` (used as is), a
    seed, or None (then ``config.seed``); a given seed gives the same result every time.
    ``stop_at`` is a `time.perf_counter` instant after which no new simulation starts (a
    rollout-count search stopped that way is marked ``truncated``). ``value_fn`` is the
    critic that values the leaves of a ``leaf_value`` search. The chosen action is
    the most visited root child (ties: higher Q, then ``config.tie_break``:
    `settings.choose_action`)."""
    if not 0 <= agent_id < len(state.agents):
        raise ValueError(f"agent_id {agent_id} is not an agent of this game")
    start = time.perf_counter()
    if not state.agents[agent_id].alive:
        return SearchResult(STOP, (0,) * NUM_ACTIONS, (0.0,) * NUM_ACTIONS, 0)
    if config.hot_rollouts is not None and config.budget_ms is None:
        config = _hot_config(config) if is_hot(state, agent_id, config.hot_radius) else config
    if config.compiled and config.rollout_policy == "policy":
        from .jit_policy import jit_policy_search

        return jit_policy_search(state, agent_id, config, _as_random(rng, config), policy_fn,
                                 stop_at)
    if config.compiled:
        from .jit_search import jit_search

        return jit_search(state, agent_id, config, _as_random(rng, config), stop_at)
    rand = _as_random(rng, config)
    s = _Search(state, agent_id, config, rand, policy_fn, value_fn)
    truncated = s.run(stop_at)
    children = s.root.children
    visits = tuple(ch.visits if ch is not None else 0 for ch in children)
    qs = tuple(ch.q if ch is not None else 0.0 for ch in children)
    action = choose_action(visits, qs, config.tie_break, rand.randrange)
    return SearchResult(action, visits, qs, s.steps, s.simulations,
                        time.perf_counter() - start, truncated, s.nodes)


def is_hot(state: State, agent_id: int, radius: int) -> bool:
    """Whether a bomb, a flame or a living opponent is within ``radius`` cells (Manhattan)
    of ``agent_id``: where `MCTSConfig.hot_rollouts` applies."""
    n = state.config.board_size
    r, c = divmod(state.agents[agent_id].position, n)
    team = state.config.team_of(agent_id)

    def near(cell: int) -> bool:
        rr, cc = divmod(cell, n)
        return abs(rr - r) + abs(cc - c) <= radius
    return (any(near(b.position) for b in state.bombs)
            or any(near(f.position) for f in state.flames)
            or any(a.alive and a.id not in team and near(a.position) for a in state.agents))


@functools.lru_cache(maxsize=64)
def _hot_config(config: MCTSConfig) -> MCTSConfig:
    return replace(config, rollouts=config.hot_rollouts, hot_rollouts=None)


__all__ = ["COMPILED_POLICIES", "ENGINES", "MCTSConfig", "Node", "PolicyFn", "ROLLOUT_POLICIES",
           "SearchResult", "ValueFn", "distinct_actions", "is_hot", "search", "select_child", "ucb"]
