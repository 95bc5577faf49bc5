"""The demonstrator funnel: every planner variant measured the same way, one row each, so
that the variants worth training with are picked from numbers, not by guess.

For each variant (an ``mcts:...`` agent spec, or any agent spec for a non-search
demonstrator such as ``rule-based``):

* **strength**: win / tie / loss in the learner's seat against Static and against
  Rule-based (`env.play.run_games`, the same seeds for every variant);
* **cost**: milliseconds per move (the mean search time of the recorded games);
* **noise**: agreement of replans with other seeds with the recorded choice, in quiet states
  (no bomb or flame on the board) and in the others (`diagnose.planner_noise`);
* **the bomb share** of its moves;
* **gates**: the share of moves a confidence gate passes (`planner_service.settings.decisive`:
  visit margin and Q gap at the given bars; the ``halves`` gate passes where two searches of
  half the simulations agree, which replans of the full search bound from above), and the
  replan agreement among the moves that pass: a gate is worth having where it keeps the
  moves other seeds would also choose;
* **offline learnability**: the paper's network trained by cross-entropy on the recorded
  choices (`diagnose.offline_imitation`): the held-out loss at its best point and at the
  end against the entropy of the training choices' marginal, which is what a state-blind
  policy gets. A choice that is a function of the state can fall well below it; rollout
  noise cannot.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np

from env.constants import LAY_BOMB
from env.play import run_games

from .diagnose import (PlannerRecord, distribution, entropy, offline_imitation, planner_noise,
                       record_planner)

GATE_BARS = {"margin": 0.2, "q-gap": 0.1}
"""The gates' bars the funnel measures (`TrainConfig.gate_threshold` defaults to 0.2)."""


@dataclass
class FunnelRow:
    """One variant's measurements (rates as shares; NaN where not measured)."""

    variant: str
    static: tuple[int, int, int]
    rule_based: tuple[int, int, int]
    ms_per_move: float
    decisions: int
    quiet_share: float
    agreement_quiet: float
    agreement_other: float
    bomb_share: float
    margin_pass: float
    margin_agreement: float
    q_gap_pass: float
    q_gap_agreement: float
    held_out_loss: float
    held_out_best: float
    marginal_entropy: float
    record_s: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _wtl(variant: str, opponent: str, game: str, games: int, seed: int, procs: int
         ) -> tuple[int, int, int]:
    if games <= 0:
        return (0, 0, 0)
    slot = run_games(game, [variant, opponent], games, seed, procs=procs,
                     preload=("planner_service", "workers")).slots[0]
    return (slot.wins, slot.ties, slot.losses)


def _gate_columns(record: PlannerRecord, gate: str, bar: float) -> tuple[float, float]:
    """(share of searched moves that pass, replan agreement among replanned ones that do)."""
    from planner_service.settings import SearchResult
    from planner_service.settings import decisive

    searched = record.visits.sum(1) > 0
    if not searched.any():
        return float("nan"), float("nan")
    passes = np.array([decisive(SearchResult(int(a), tuple(int(v) for v in n),
                                             tuple(float(x) for x in q), 0), gate, bar)
                       for a, n, q in zip(record.actions, record.visits, record.q_values)])
    share = float(passes[searched].mean())
    if not len(record.replanned):
        return share, float("nan")
    chosen = record.actions[record.replanned]
    agree = (record.replans == chosen[:, None]).mean(1)
    kept = passes[record.replanned]
    return share, float(agree[kept].mean()) if kept.any() else float("nan")


def funnel_row(variant: str, game: str = "mini", games: int = 100, record_games: int = 12,
               replans: int = 4, steps: int = 2000, lr: float = 1e-3, seed: int = 0,
               procs: int = 1, echo: Callable[[str], None] | None = None) -> FunnelRow:
    """Measure one variant (see the module docstring)."""
    from planner_service.agent import parse_spec, split_fallback

    name, _, argument = variant.partition(":")
    start = time.perf_counter()
    if name == "mcts":
        search_part, fallback = split_fallback(argument)
        record = record_planner(game, "static", record_games, seed=seed, replans=replans,
                                settings=parse_spec(search_part), fallback=fallback)
    else:
        record = record_planner(game, "static", record_games, seed=seed, replans=0,
                                demonstrator=variant)
    record_s = time.perf_counter() - start
    noise = planner_noise(record) if len(record.replanned) else None
    # Eleven points, so that the best held-out loss (early stopping) is seen as well as the
    # last: a short-game demonstrator recorded over few games has few decisions, and the
    # check then overfits them (the end above the marginal's entropy says so, not that
    # the choices cannot be learned).
    curve = offline_imitation(record, steps=steps, lr=lr, seed=seed, points=11)
    quiet_n = int(record.quiet[record.game >= _split_of(record)].sum())
    other_n = int((~record.quiet[record.game >= _split_of(record)]).sum())
    held_outs = [_held_out(point, quiet_n, other_n) for point in curve]
    train = record.actions[record.game < _split_of(record)]
    margin = _gate_columns(record, "margin", GATE_BARS["margin"])
    q_gap = _gate_columns(record, "q-gap", GATE_BARS["q-gap"])
    static = _wtl(variant, "static", game, games, seed, procs)
    if echo is not None:
        echo(f"{variant}: against static {static}")
    rule = _wtl(variant, "rule-based", game, games, seed, procs)
    if echo is not None:
        echo(f"{variant}: against rule-based {rule}")
    nan = float("nan")
    return FunnelRow(
        variant, static, rule,
        ms_per_move=float(np.mean(record.search_s)) * 1000 if len(record.search_s) else nan,
        decisions=len(record.actions), quiet_share=float(record.quiet.mean()),
        agreement_quiet=noise.agreement_quiet if noise else nan,
        agreement_other=noise.agreement_other if noise else nan,
        bomb_share=float((record.actions == LAY_BOMB).mean()),
        margin_pass=margin[0], margin_agreement=margin[1],
        q_gap_pass=q_gap[0], q_gap_agreement=q_gap[1],
        held_out_loss=float(held_outs[-1]), held_out_best=float(min(held_outs)),
        marginal_entropy=entropy(distribution(train)),
        record_s=record_s)


def _held_out(point, quiet_n: int, other_n: int) -> float:
    """The held-out loss of one point of the offline check, over quiet and other states."""
    if quiet_n and other_n:
        return ((point.test_loss_quiet * quiet_n + point.test_loss_other * other_n)
                / (quiet_n + other_n))
    return point.test_loss_quiet if quiet_n else point.test_loss_other


def _split_of(record: PlannerRecord) -> int:
    from .diagnose import _split

    return _split(record, 0.2)


def _pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{x:.0%}"


def format_funnel(rows: list[FunnelRow], games: int) -> str:
    """The funnel as one table, a row per variant, and what its columns mean."""
    width = max([28] + [len(r.variant) for r in rows])  # whole names: they are the specs
    head = (f"{'variant':{width}s} {'vs static W/T/L':>16s} {'vs rule-based W/T/L':>20s} "
            f"{'ms/move':>8s} {'agree q/o':>10s} {'bomb':>5s} "
            f"{'margin pass/agree':>18s} {'q-gap pass/agree':>17s} "
            f"{'held-out best/end / marginal':>29s}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r.variant:{width}s} {'/'.join(map(str, r.static)):>16s} "
            f"{'/'.join(map(str, r.rule_based)):>20s} {r.ms_per_move:8.2f} "
            f"{_pct(r.agreement_quiet) + '/' + _pct(r.agreement_other):>10s} "
            f"{r.bomb_share:5.1%} "
            f"{_pct(r.margin_pass) + ' / ' + _pct(r.margin_agreement):>18s} "
            f"{_pct(r.q_gap_pass) + ' / ' + _pct(r.q_gap_agreement):>17s} "
            f"{r.held_out_best:9.3f}/{r.held_out_loss:.3f} / {r.marginal_entropy:.3f}")
    lines += ["",
              f"W/T/L: {games} games in the learner's seat (slot 0) against each opponent; "
              "ms/move: mean search time of the recorded games; agree q/o: replans with "
              "other seeds that chose the recorded action, quiet / other states; bomb: "
              "share of moves that lay a bomb; gates (margin "
              f"{GATE_BARS['margin']:g} of the visits, q-gap {GATE_BARS['q-gap']:g}): share "
              "of searched moves passing, and replan agreement among passing moves; "
              "held-out best/end / marginal: offline imitation's held-out cross-entropy at "
              "its best point (of 11) and at the end, against the entropy of the choices' "
              "marginal (a state-blind policy); an end far above the best is overfitting "
              "(few recorded decisions), so compare the best."]
    return "\n".join(lines)


def run_funnel(variants: list[str], game: str = "mini", games: int = 100,
               record_games: int = 12, replans: int = 4, steps: int = 2000, lr: float = 1e-3,
               seed: int = 0, procs: int = 1, echo: Callable[[str], None] | None = None
               ) -> tuple[list[FunnelRow], str]:
    """Every variant's `FunnelRow` and the table."""
    rows = []
    for v in variants:
        rows.append(funnel_row(v, game, games, record_games, replans, steps, lr, seed, procs,
                               echo))
        if echo is not None:  # each row as it is measured: a long funnel keeps its rows
            echo(format_funnel(rows[-1:], games).splitlines()[2])
    return rows, format_funnel(rows, games)


__all__ = ["FunnelRow", "GATE_BARS", "format_funnel", "funnel_row", "run_funnel"]
