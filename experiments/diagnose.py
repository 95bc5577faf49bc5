"""What does the MCTS demonstrator demonstrate, and can the network learn it?

Three measurements behind ``pi-a3c analyze planner`` (results in ``docs/results.md``):

* **What it chooses.** The planner plays the learner's seat against the opponent; every
  decision is recorded with the learner's feature planes, the chosen action, the root's
  visits and Q values, and whether the state was *quiet* (no bomb and no flame anywhere on
  the board). The action distribution is reported for quiet states and the rest.
* **How much of a choice is noise.** Every ``replan_every``-th state is planned again with
  ``replans`` other seeds: the share of replans that agree with the recorded choice, and the
  entropy of the replanned actions. A planner whose choice in a state is fixed agrees 100%;
  one that draws among equal values agrees about ``1/k`` with ``k`` the actions it draws among.
* **Whether imitation can fall.** The paper's network is trained by supervised cross-entropy
  on the recorded choices (Adam with the run's settings, batches the size of one segment),
  games split into a training and a held-out part, and the held-out loss and accuracy are
  printed as it trains, for quiet and other states apart. If the choices are mostly noise the
  loss can only fall to the entropy of the planner's marginal, whatever the network.
"""
from __future__ import annotations

import random
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from env import get_config, new_game, step
from env.agents import ask, make_agent
from env.features import FeatureEncoder
from env.observe import observe
from env.state import State
from planner_service.mcts import MCTSConfig, search

from workers.losses import soft_imitation_loss, visit_share_targets
from workers.model import build_model

ACTION_NAMES = ("stop", "up", "down", "left", "right", "bomb")


@dataclass
class PlannerRecord:
    """Every decision of the recorded games (arrays of equal length) and the replans."""

    features: np.ndarray
    """[D, P, n, n] float32: the learner's planes before each decision (P = 28, or 29 with
    the recent-cells plane)."""
    actions: np.ndarray
    """[D] int64: the planner's choices."""
    visits: np.ndarray
    """[D, 6]: root visits per action."""
    q_values: np.ndarray
    """[D, 6]: root Q per action (0 where never visited)."""
    quiet: np.ndarray
    """[D] bool: no bomb and no flame on the board."""
    game: np.ndarray
    """[D] int: the game each decision belongs to."""
    replanned: np.ndarray
    """[R] int: indices of the decisions planned again."""
    replans: np.ndarray
    """[R, k] int64: the actions chosen by ``k`` other seeds in those states."""
    outcomes: list[str]
    """Per game: ``win``, ``tie`` or ``loss`` for the planner."""
    search_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """[D] seconds each decision's search took (empty for an agent's decisions)."""


def is_quiet(state: State) -> bool:
    """No bomb and no flame anywhere on the board: a state where, for a shallow search,
    every action's value is about the same and its choice is mostly rollout noise."""
    return not state.bombs and not state.flames


def record_planner(game: str = "mini", opponent: str = "static", games: int = 40,
                   rollouts: int = 75, depth: int = 10, seed: int = 0, replan_every: int = 10,
                   replans: int = 8, echo: Callable[[str], None] | None = None,
                   demonstrator: str | None = None,
                   settings: MCTSConfig | None = None, fallback: Any = None,
                   recent_cells: bool = False) -> PlannerRecord:
    """Play ``games`` games with the planner in the learner's seat and record every decision.

    With ``demonstrator`` (an agent spec, e.g. ``rule-based``: what `TrainConfig.
    demonstrator_agent` imitates) that agent plays the learner's seat instead, one fresh agent
    per game; its visits and Q-values are recorded as zeros. Its replans are fresh agents of
    the same spec with other seeds, each asked the state's observation once: they share the
    board but not the playing agent's memory (the rule-based agent's last cells) or its
    random draws, so their agreement is the share of its choices that the board alone
    fixes, which is what a feed-forward network of the board can learn. ``settings`` (a
    planner variant, e.g. from an ``mcts:...`` spec) replaces ``rollouts`` and ``depth``.
    ``recent_cells`` records the 29 planes of a `TrainConfig.recent_cells` network: the
    offline check then says how much of the choice the board and the learner's last cells
    fix together."""
    config = get_config(game)
    settings = MCTSConfig(rollouts=rollouts, depth=depth) if settings is None else settings
    seeds = np.random.SeedSequence(seed)
    game_rng, planner_seed, replan_seed = (np.random.default_rng(s) for s in seeds.spawn(3))
    planner_rng = random.Random(int(planner_seed.integers(2**63)))
    feats, actions, visits, qs, quiet, game_ids = [], [], [], [], [], []
    replanned, replanned_actions, outcomes, search_s = [], [], [], []
    for g in range(games):
        state = new_game(config, int(game_rng.integers(2**31)))
        me = int(game_rng.integers(config.num_agents))
        encoder = FeatureEncoder(config, me, recent_cells)
        encoder.reset()
        expert = None
        if demonstrator is not None:
            expert = _seated(demonstrator, int(game_rng.integers(2**31)), me, config)
        backup = None
        if fallback is not None:
            backup = _seated(fallback.spec, int(game_rng.integers(2**31)), me, config)
        opponents = {a.id: _seated(opponent, int(game_rng.integers(2**31)), a.id, config)
                     for a in state.agents if a.id != me}
        while True:
            mine = observe(state, me)
            feats.append(encoder.encode(mine))
            if expert is None:
                result = search(state, me, settings, planner_rng)
                choice, n, q = result.action, result.visits, result.q_values
                search_s.append(result.elapsed_s)
                other = None if backup is None else int(ask(backup, mine, state))
                choice = _with_fallback(result, fallback, other)
            else:
                choice = int(ask(expert, mine, state))
                n, q = np.zeros(6), np.zeros(6)
            actions.append(choice)
            visits.append(n)
            qs.append(q)
            quiet.append(is_quiet(state))
            game_ids.append(g)
            if replans and (len(actions) - 1) % replan_every == 0:
                replanned.append(len(actions) - 1)
                if expert is None:
                    replanned_actions.append([
                        _with_fallback(search(state, me, settings,
                                              random.Random(int(replan_seed.integers(2**63)))),
                                       fallback, other) for _ in range(replans)])
                else:
                    replanned_actions.append([
                        _fresh_answer(demonstrator, int(replan_seed.integers(2**31)), me,
                                      config, mine, state) for _ in range(replans)])
            joint = [0] * config.num_agents
            for i, agent in opponents.items():
                if state.agents[i].alive:
                    obs = observe(state, i)
                    joint[i] = int(ask(agent, obs, state))
            joint[me] = choice
            res = step(state, joint)
            state = res.state
            if res.done or not state.agents[me].alive:
                outcomes.append("loss" if not state.agents[me].alive
                                else "win" if res.rewards[me] > 0 else "tie")
                break
        if echo is not None:
            echo(f"game {g + 1}/{games}: {outcomes[-1]} after {state.step_count} steps")
    return PlannerRecord(np.stack(feats).astype(np.float32), np.asarray(actions, np.int64),
                         np.asarray(visits), np.asarray(qs), np.asarray(quiet, bool),
                         np.asarray(game_ids), np.asarray(replanned, np.int64),
                         np.asarray(replanned_actions, np.int64).reshape(len(replanned), replans),
                         outcomes, np.asarray(search_s, dtype=np.float64))


def _seated(spec: str, seed: int, slot: int, config: Any) -> Any:
    """A new agent of ``spec`` in ``slot`` of a game of ``config``, reset for its start."""
    agent = make_agent(spec, seed=seed)
    agent.init_agent(slot, config)
    agent.reset()
    return agent


def _fresh_answer(spec: str, seed: int, me: int, config: Any, obs: Any, state: Any) -> int:
    """What a new agent of ``spec`` (no memory of the game so far) plays in this state."""
    agent = _seated(spec, seed, me, config)
    try:
        return int(ask(agent, obs, state))
    finally:
        agent.shutdown()


def _with_fallback(result: Any, fallback: Any, other: int | None) -> int:
    """The search's action, or the fallback agent's answer ``other`` where the search was
    not decisive by the fallback's test."""
    if fallback is None:
        return int(result.action)
    from planner_service.settings import decisive

    return int(result.action) if decisive(result, fallback.gate, fallback.threshold) else other


def distribution(actions: np.ndarray) -> np.ndarray:
    """[6] share of each action."""
    if len(actions) == 0:
        return np.zeros(6)
    return np.bincount(actions, minlength=6) / len(actions)


def entropy(p: np.ndarray) -> float:
    """Entropy in nats of a distribution (zeros ignored)."""
    p = p[p > 0]
    return float(-(p * np.log(p)).sum())


@dataclass
class NoiseReport:
    agreement_quiet: float
    agreement_other: float
    replan_entropy_quiet: float
    replan_entropy_other: float
    states_quiet: int
    states_other: int


def planner_noise(record: PlannerRecord) -> NoiseReport:
    """How often other seeds choose what the recorded planner chose, quiet and other states."""
    if len(record.replanned) == 0:
        raise ValueError("the record has no replanned states (replans=0)")
    chosen = record.actions[record.replanned]
    agree = (record.replans == chosen[:, None]).mean(1)
    ent = np.array([entropy(distribution(row)) for row in record.replans])
    quiet = record.quiet[record.replanned]

    def mean(x: np.ndarray) -> float:
        return float(x.mean()) if len(x) else float("nan")

    return NoiseReport(mean(agree[quiet]), mean(agree[~quiet]), mean(ent[quiet]),
                       mean(ent[~quiet]), int(quiet.sum()), int((~quiet).sum()))


@dataclass
class ImitationPoint:
    step: int
    epochs: float
    train_loss: float
    test_loss_quiet: float
    test_accuracy_quiet: float
    test_loss_other: float
    test_accuracy_other: float


def visit_shares(record: PlannerRecord) -> np.ndarray:
    """[D, 6] float32: each decision's visit counts as shares (the soft imitation target of
    ``imitation_target = "visits"``); a decision without visits (an agent's) is the one-hot
    of its action."""
    return visit_share_targets(record.visits, record.actions)


@dataclass
class SoftFloor:
    """What the held-out soft cross-entropy is to be read against, on quiet / other test
    states: the targets' own entropy (the floor: a perfect fit) and the cross-entropy of
    always predicting the training states' mean target (what a state-blind policy gets)."""

    entropy_quiet: float
    entropy_other: float
    marginal_quiet: float
    marginal_other: float


def soft_floor(record: PlannerRecord, held_out: float = 0.2) -> SoftFloor:
    """`SoftFloor` of the visit-share targets, with `offline_imitation`'s split."""
    split = _split(record, held_out)
    shares = visit_shares(record)
    mean = shares[record.game < split].mean(0)
    test = record.game >= split

    def ce(mask: np.ndarray, q: np.ndarray | None) -> float:
        if not mask.any():
            return float("nan")
        p = shares[mask]
        logq = np.log(np.clip(p if q is None else np.broadcast_to(q, p.shape), 1e-12, None))
        return float(-(p * logq).sum(1).mean())
    quiet, other = test & record.quiet, test & ~record.quiet
    return SoftFloor(ce(quiet, None), ce(other, None), ce(quiet, mean), ce(other, mean))


def _split(record: PlannerRecord, held_out: float) -> int:
    n_games = int(record.game.max()) + 1
    if n_games < 2:
        raise ValueError(f"need at least 2 games to hold one out, got {n_games}")
    return min(n_games - 1, max(1, int(round(n_games * (1 - held_out)))))


def offline_imitation(record: PlannerRecord, steps: int = 5000, lr: float = 1e-4,
                      batch: int = 20, held_out: float = 0.2, eps: float = 1e-5,
                      weight_decay: float = 1e-5, seed: int = 0, points: int = 6,
                      target: str = "action") -> list[ImitationPoint]:
    """Train the paper's network on the planner's choices (cross-entropy, Adam) and report
    the training and held-out loss at ``points`` evenly spaced steps. The last
    ``held_out`` share of the games is held out, so no state of a test game is trained on.
    ``target = "visits"`` trains and measures the soft cross-entropy against the search's
    visit shares instead (`visit_shares`; read it against `soft_floor`); the accuracy is
    still agreement with the chosen action."""
    if target not in ("action", "visits"):
        raise ValueError(f"target must be 'action' or 'visits', got {target!r}")
    split = _split(record, held_out)
    train = np.flatnonzero(record.game < split)
    test = record.game >= split
    x = torch.from_numpy(record.features)
    y = torch.from_numpy(record.actions)
    soft = torch.from_numpy(visit_shares(record)) if target == "visits" else None

    def loss_of(logits: torch.Tensor, rows: Any) -> torch.Tensor:
        if soft is None:
            return F.cross_entropy(logits, y[rows])
        return soft_imitation_loss(logits, soft[rows])
    model = build_model(record.features.shape[-1], seed=seed, planes=record.features.shape[1])
    opt = torch.optim.Adam(model.parameters(), lr=lr, eps=eps, weight_decay=weight_decay)
    rng = np.random.default_rng(seed)

    def measure(mask: np.ndarray) -> tuple[float, float]:
        if not mask.any():
            return float("nan"), float("nan")
        with torch.inference_mode():
            logits = model(x[mask]).logits
        rows = torch.from_numpy(np.flatnonzero(mask))
        loss = float(loss_of(logits, rows))
        return loss, float((logits.argmax(1) == y[rows]).float().mean())

    marks = {int(round(steps * k / (points - 1))) for k in range(points)} if points > 1 else {steps}
    out: list[ImitationPoint] = []
    train_mask = record.game < split
    for k in range(steps + 1):
        if k in marks:
            lq, aq = measure(test & record.quiet)
            lo, ao = measure(test & ~record.quiet)
            out.append(ImitationPoint(k, k * batch / len(train), measure(train_mask)[0],
                                      lq, aq, lo, ao))
        if k == steps:
            break
        b = torch.from_numpy(rng.choice(train, batch))
        loss = loss_of(model(x[b]).logits, b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return out


def describe(record: PlannerRecord, noise: NoiseReport | None,
             curves: dict[float, list[ImitationPoint]], elapsed_s: float,
             target: str = "action", floor: SoftFloor | None = None) -> str:
    """The human-readable report of ``pi-a3c analyze planner`` (``curves`` trained on
    ``target``; ``floor`` read with visit-share targets)."""
    lines = [f"{len(record.actions)} decisions in {len(record.outcomes)} games "
             f"(demonstrator: {record.outcomes.count('win')} wins, {record.outcomes.count('tie')} "
             f"ties, {record.outcomes.count('loss')} losses), {elapsed_s:.0f} s",
             f"quiet states (no bomb or flame on the board): {record.quiet.mean():.1%}"]
    header = "           " + " ".join(f"{n:>6}" for n in ACTION_NAMES) + "  entropy"
    lines.append(header)
    for name, mask in (("all", np.ones_like(record.quiet)), ("quiet", record.quiet),
                       ("other", ~record.quiet)):
        p = distribution(record.actions[mask])
        lines.append(f"{name:>10} " + " ".join(f"{v:6.3f}" for v in p) + f"  {entropy(p):.3f}")
    lines.append(f"(ln 6 = {np.log(6):.3f}: uniform)")
    if noise is not None:
        lines.append(f"replanned with other seeds: agreement with the choice {noise.agreement_quiet:.1%} "
                     f"in {noise.states_quiet} quiet states, {noise.agreement_other:.1%} in "
                     f"{noise.states_other} others; entropy of the replans "
                     f"{noise.replan_entropy_quiet:.3f} / {noise.replan_entropy_other:.3f}")
    if floor is not None:
        lines.append(f"visit-share targets, held-out quiet / other: their entropy (a perfect "
                     f"fit) {floor.entropy_quiet:.3f} / {floor.entropy_other:.3f}; the "
                     f"training mean target (state-blind) {floor.marginal_quiet:.3f} / "
                     f"{floor.marginal_other:.3f}")
    what = "visit shares, soft cross-entropy" if target == "visits" else "chosen action"
    for lr, points in curves.items():
        lines.append(f"offline imitation of the {what}, lr {lr:g} (held-out loss / accuracy):")
        for p in points:
            lines.append(f"  step {p.step:6d} ({p.epochs:4.1f} epochs): train {p.train_loss:.3f}  "
                         f"quiet {p.test_loss_quiet:.3f} / {p.test_accuracy_quiet:.2f}  "
                         f"other {p.test_loss_other:.3f} / {p.test_accuracy_other:.2f}")
    return "\n".join(lines)


def analyze_planner(game: str, opponent: str, games: int, rollouts: int, depth: int, seed: int,
                    steps: int, lrs: list[float], replans: int = 8,
                    echo: Callable[[str], None] | None = None,
                    demonstrator: str | None = None, target: str = "action",
                    recent_cells: bool = False) -> str:
    """Record, measure the noise, train offline (on ``target``: the chosen action or the
    visit shares); return the report."""
    start = time.perf_counter()
    record = record_planner(game, opponent, games, rollouts, depth, seed, replans=replans,
                            echo=echo, demonstrator=demonstrator, recent_cells=recent_cells)
    noise = planner_noise(record) if len(record.replanned) else None
    curves = {lr: offline_imitation(record, steps=steps, lr=lr, seed=seed, target=target)
              for lr in lrs}
    floor = soft_floor(record) if target == "visits" else None
    return describe(record, noise, curves, time.perf_counter() - start, target, floor)
