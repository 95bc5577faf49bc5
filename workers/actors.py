"""What a demonstrator acts with, one batch of games at a time (`workers.rollout.BatchActor`):
the shallow MCTS planner (`PlannerActor`, the paper's demonstrator) or an agent in the
learner's seat (`ExpertActor`, e.g. the rule-based agent). A3C workers act with the network
(`workers.rollout.network_actor`).

Both read the games they act in from the worker's matches (``matches[g].state`` and
``.learner``); with the action filter on, their choice is restricted to the allowed
actions."""
from __future__ import annotations

import time
from typing import Any, Callable, Sequence

import numpy as np
import torch

from env.state import State

from planner_service.settings import decisive

from .config import TrainConfig, planner_settings
from .losses import visit_share_targets
from .rollout import Choices, Match, critic_values, network_actor, policy_probabilities
from .seeding import EXPERT, GAMES, PLANNER, int_seed

PLANNER_RETRY_S = 30.0
"""After a planner-service failure, a demonstrator plans in-process this long before it
tries the service again."""


class PlannerActor:
    """Acts with the UCT planner: in this process, or through a planner service
    (``config.planner``) with every game's move asked at once. A service that fails or is
    late does not stop the worker: it plans in-process for `PLANNER_RETRY_S`, then tries the
    service again. ``heartbeat`` is called between in-process searches (a round of them can
    take a while) and after each service round, so the server keeps seeing the worker."""

    def __init__(self, config: TrainConfig, matches: Sequence[Match], model: torch.nn.Module,
                 seeds: np.random.SeedSequence, rng: np.random.Generator,
                 heartbeat: Callable[[], None], log: Callable[[str], None],
                 planner_keys: Any = None) -> None:
        self.matches = matches
        self.rng = rng
        self.heartbeat = heartbeat
        self.log = log
        self.gate = config.imitation_gate
        self.threshold = config.gate_threshold
        self.floor = config.gate_floor
        self.settings = planner_settings(config, seed=int_seed(seeds, PLANNER))
        self.policy_fn = (policy_probabilities(model) if config.rollout_policy == "policy"
                          else None)
        self.value_fn = critic_values(model) if config.leaf_value else None
        self.soft = config.imitation_target == "visits"
        self.targets = config.search_targets
        self.fallback = (ExpertActor(config, matches, seeds, rng, config.demonstrator_fallback)
                         if config.demonstrator_fallback is not None else None)
        self.fallback_test = (config.fallback_gate, config.fallback_threshold)
        self.fell_back = 0
        """Moves the fallback agent chose (`TrainConfig.demonstrator_fallback`)."""
        self.moves = 0
        """Moves planned, and how many of them passed the gate (all, without one)."""
        self.imitated = 0
        self.service: Any = None
        self.retry_at = 0.0
        if config.planner is not None:
            from planner_service.client import PlannerClient

            self.service = PlannerClient(config.planner, timeout_s=config.timeout_s,
                                         settings=self.settings, keys=planner_keys)

    def plan_here(self, requests: list[tuple[State, int]]) -> list[Any]:
        from planner_service.mcts import search

        plans = []
        for state, agent_id in requests:
            plans.append(search(state, agent_id, self.settings, self.rng, self.policy_fn,
                                value_fn=self.value_fn))
            self.heartbeat()
        return plans

    def plan(self, requests: list[tuple[State, int]]) -> list[Any]:
        if self.service is None or time.monotonic() < self.retry_at:
            return self.plan_here(requests)
        from planner_service.client import PlannerError

        try:
            plans = self.service.plan_many(requests)
        except PlannerError as exc:
            self.retry_at = time.monotonic() + PLANNER_RETRY_S
            self.log(f"planner service: {exc}; planning in-process for "
                     f"{PLANNER_RETRY_S:.0f} s")
            return self.plan_here(requests)
        self.heartbeat()
        return plans

    def __call__(self, features: torch.Tensor, games: list[int],
                 allowed: np.ndarray | None = None) -> list[int] | Choices:
        requests = [(self.matches[g].state, self.matches[g].learner) for g in games]
        if self.gate == "halves":
            first, second = self.plan(requests), self.plan(requests)
            plans = [merge_halves(a, b, self.settings.tie_break, self.rng)
                     for a, b in zip(first, second)]
            passed = [a.action == b.action for a, b in zip(first, second)]
        else:
            plans = self.plan(requests)
            passed = [decisive(p, self.gate, self.threshold) for p in plans]
        if allowed is None:
            actions = [int(p.action) for p in plans]
        else:
            actions = [filtered_choice(p, allowed[k]) for k, p in enumerate(plans)]
        if self.fallback is not None:
            # The fallback agents are asked every move (their memory of the episode holds);
            # their answer stands where the search was not decisive.
            others = self.fallback(features, games, allowed)
            for k, plan in enumerate(plans):
                if not decisive(plan, *self.fallback_test):
                    actions[k] = int(others[k])
                    self.fell_back += 1
        self.moves += len(actions)
        self.imitated += sum(passed)
        if not self.targets:
            return actions
        targets = (visit_targets(plans, actions, allowed) if self.soft
                   else np.eye(6, dtype=np.float32)[actions])
        # A move that fails the gate has an all-zero target (or one scaled to the floor's
        # weight, `TrainConfig.gate_floor`): it adds nothing (or that much) to the (soft)
        # imitation loss, whose mean stays over every frame.
        targets *= np.where(passed, 1.0, self.floor).astype(np.float32)[:, None]
        return Choices(actions, targets)

    def close(self) -> None:
        if self.service is not None:
            self.service.close()
            self.service = None
        if self.fallback is not None:
            self.fallback.close()


class ExpertActor:
    """Acts with, and so teaches, an agent (`TrainConfig.demonstrator_agent`, e.g.
    ``rule-based``) in the learner's seat of each game instead of the planner: one agent per
    game, re-seated and reset when that game's episode changes. Where the filter forbids
    its choice, a uniformly drawn allowed action instead (the filter knows better)."""

    def __init__(self, config: TrainConfig, matches: Sequence[Match],
                 seeds: np.random.SeedSequence, rng: np.random.Generator,
                 spec: str | None = None) -> None:
        from env.agents import make_agent

        self.matches = matches
        self.rng = rng
        spec = config.demonstrator_agent if spec is None else spec
        self.experts = [make_agent(spec, seed=int_seed(seeds, GAMES, g, EXPERT))
                        for g in range(len(matches))]
        self.seated = [-1] * len(matches)  # the episode each game's agent was reset for

    def __call__(self, features: torch.Tensor, games: list[int],
                 allowed: np.ndarray | None = None) -> list[int]:
        from env.agents import ask
        from env.observe import observe

        actions = []
        for k, g in enumerate(games):
            match, expert = self.matches[g], self.experts[g]
            if self.seated[g] != match.episodes:
                expert.init_agent(match.learner, match.config)
                expert.reset()
                self.seated[g] = match.episodes
            state = match.state
            a = int(ask(expert, observe(state, match.learner), state))
            if allowed is not None and not allowed[k][a]:
                a = int(self.rng.choice(np.flatnonzero(allowed[k])))
            actions.append(a)
        return actions

    def close(self) -> None:
        for expert in self.experts:
            expert.shutdown()


class LearnerPlays:
    """A demonstrator that teaches in the learner's own states (`TrainConfig.
    demonstrator_plays` below 1, DAgger's mixture): every move the demonstrator (``teacher``,
    a `PlannerActor` or `ExpertActor`, asked as usual so that an agent's memory of the
    episode holds) chooses, and with probability ``share`` its choice is played; otherwise
    the learner's policy plays, sampled as an A3C worker samples it (within the action filter
    when it is on). The targets are the teacher's: its soft or gated rows where it has them,
    else the one-hot of its choice, on every move whoever played it."""

    def __init__(self, teacher: Any, model: torch.nn.Module, share: float,
                 rng: np.random.Generator) -> None:
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"share must be in [0, 1], got {share}")
        self.teacher = teacher
        self.share = share
        self.rng = rng
        self.learner = network_actor(model, rng)
        self.moves = 0
        self.played_by_learner = 0
        """Moves the learner played (the rest, ``moves`` minus these, the teacher's)."""

    def __call__(self, features: torch.Tensor, games: list[int],
                 allowed: np.ndarray | None = None) -> Choices:
        taught = (self.teacher(features, games) if allowed is None
                  else self.teacher(features, games, allowed))
        if isinstance(taught, Choices):
            choices, targets = np.asarray(taught.actions, dtype=np.int64), taught.targets
        else:
            choices = np.asarray(taught, dtype=np.int64)
            targets = np.eye(6, dtype=np.float32)[choices]
        own = np.asarray(self.learner(features, games, allowed), dtype=np.int64)
        learner_moves = self.rng.random(len(games)) >= self.share
        self.moves += len(games)
        self.played_by_learner += int(learner_moves.sum())
        return Choices(np.where(learner_moves, own, choices).tolist(), targets)

    def close(self) -> None:
        self.teacher.close()


def merge_halves(first: Any, second: Any, tie_break: str, rng: np.random.Generator) -> Any:
    """One search result from two half-searches of the same state: visits summed, Q the
    visit-weighted mean, the action chosen on them as one search chooses
    (`planner_service.settings.choose_action`)."""
    from dataclasses import replace

    from planner_service.settings import choose_action

    visits = tuple(int(a) + int(b) for a, b in zip(first.visits, second.visits))
    q = tuple((fa * qa + fb * qb) / (fa + fb) if fa + fb else 0.0
              for fa, qa, fb, qb in zip(first.visits, first.q_values, second.visits,
                                        second.q_values))
    action = choose_action(visits, q, tie_break, lambda k: int(rng.integers(k)))
    return replace(first, action=action, visits=visits, q_values=q,
                   simulated_steps=first.simulated_steps + second.simulated_steps,
                   simulations=first.simulations + second.simulations,
                   elapsed_s=first.elapsed_s + second.elapsed_s,
                   truncated=first.truncated or second.truncated,
                   tree_nodes=first.tree_nodes + second.tree_nodes)


def visit_targets(plans: Sequence[Any], actions: Sequence[int],
                  allowed: np.ndarray | None = None) -> np.ndarray:
    """[B, 6] float32: each search's visit counts as shares (the soft imitation target),
    restricted to the allowed actions when the filter is on. A search with no visits left
    (none allowed, or no simulation) gives the one-hot of the action taken."""
    return visit_share_targets([p.visits for p in plans], actions, allowed)


def filtered_choice(result: Any, allowed: np.ndarray) -> int:
    """The planner's action if the action filter allows it, else the allowed action the
    search visited most (ties: higher Q, then the lower action), as the search itself ranks."""
    if allowed[int(result.action)]:
        return int(result.action)
    ok = np.flatnonzero(allowed)
    return int(max(ok, key=lambda a: (result.visits[a], result.q_values[a], -a)))


def teaching_report(act: Any) -> str:
    """What a demonstrator's actor did over its run, for the worker's last log line: how
    many moves the learner played (`LearnerPlays`), how many of the planned moves the
    fallback agent chose (``demonstrator_fallback``) and how many passed the imitation gate.
    Empty for an actor that keeps none of these counts."""
    parts = []
    played = getattr(act, "played_by_learner", None)
    if played is not None:
        parts.append(f"the learner played {played} of its {act.moves} moves")
    planner = getattr(act, "teacher", act)
    if isinstance(planner, PlannerActor) and planner.moves:
        if planner.fallback is not None:
            parts.append(f"the fallback agent chose {planner.fell_back} of the "
                         f"{planner.moves} moves planned "
                         f"({planner.fell_back / planner.moves:.0%})")
        if planner.gate != "none":
            parts.append(f"{planner.imitated} of the {planner.moves} planned moves passed "
                         f"the imitation gate ({planner.imitated / planner.moves:.0%})")
    return "".join(f"; {p}" for p in parts)


__all__ = ["ExpertActor", "LearnerPlays", "PLANNER_RETRY_S", "PlannerActor", "decisive",
           "filtered_choice", "merge_halves", "teaching_report", "visit_targets"]
