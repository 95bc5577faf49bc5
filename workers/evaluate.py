"""Evaluate a trained network: win/tie/loss and suicide rates of the greedy and the sampled
policy against an opponent, on fresh games."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from env import get_config
from env.board import START_LAYOUTS, draws_start_layouts

from .model import ActorCritic, model_for_weights
from .rollout import KernelMatch, network_actor
from .seeding import ACTING, GAMES, as_sequence, child, generator

MODES = ("greedy", "sampled")
FILTERED_MODES = ("greedy+filter", "sampled+filter")
"""The same policies behind the action filter (`env.agents.safety`): what a run trained with
``action_filter`` acts with; the plain modes then show what the network learned alone."""


@dataclass(frozen=True)
class EvalResult:
    """Outcomes of ``games`` episodes of one acting mode."""

    mode: str
    games: int
    wins: int
    ties: int
    losses: int
    suicides: int
    """Deaths caused by the learner's own bomb, its blast or its flames (the paper's count)."""
    mean_length: float
    mean_reward: float = float("nan")
    """Mean of the learner's episode rewards (NaN where a caller did not measure it)."""
    suicides_blast: int = 0
    """Deaths by the learner's own blast on the explosion step only (the older count)."""
    game: str = ""
    """The game config played ("" where a caller did not say)."""
    by_layout: tuple[tuple[str, int, int, int, int], ...] = ()
    """``(layout, games, wins, ties, losses)`` per start layout played
    (`env.board.START_LAYOUTS`, in that order; two-agent games only)."""

    def rate(self, count: int) -> float:
        return count / self.games if self.games else 0.0

    def layout_win_rates(self) -> dict[str, float]:
        """Win rate per start layout played."""
        return {name: wins / games for name, games, wins, _, _ in self.by_layout if games}

    def to_dict(self) -> dict:
        return {"mode": self.mode, "games": self.games, "wins": self.wins, "ties": self.ties,
                "losses": self.losses, "suicides": self.suicides,
                "win_rate": self.rate(self.wins), "tie_rate": self.rate(self.ties),
                "loss_rate": self.rate(self.losses), "suicide_rate": self.rate(self.suicides),
                "suicides_blast": self.suicides_blast,
                "suicide_blast_rate": self.rate(self.suicides_blast),
                "mean_length": self.mean_length, "mean_reward": self.mean_reward,
                "game": self.game,
                **{f"{key}_{name}": value for name, games, wins, ties, losses in self.by_layout
                   for key, value in (("games", games), ("wins", wins),
                                      ("win_rate", wins / games if games else None))}}


LAYOUT_CHOICES = ("natural", "stratified")
"""How evaluation games choose their start layouts: as the game draws them (``natural``: on
mini 2 in 3 games start adjacent), or in equal shares of every layout the game can start in
(``stratified``: game g of a round starts in layout g mod 3 on mini), so that each layout's
win rate is measured on a third of the games and the overall rate weighs them alike."""


def evaluate_model(model: ActorCritic, game: str, opponent: str, games: int, mode: str,
                   seed: int = 0, on_game: Callable[[], None] | None = None,
                   layouts: str = "natural") -> EvalResult:
    """Play ``games`` episodes with the network acting greedily or by sampling (behind the
    action filter for the ``+filter`` modes); ``on_game()`` is called after each (progress).
    The result counts outcomes per start layout too (``layouts``: `LAYOUT_CHOICES`)."""
    if mode not in MODES + FILTERED_MODES:
        raise ValueError(f"mode must be one of {MODES + FILTERED_MODES}, got {mode!r}")
    if layouts not in LAYOUT_CHOICES:
        raise ValueError(f"layouts must be one of {LAYOUT_CHOICES}, got {layouts!r}")
    if get_config(game).board_size != model.board_size:
        raise ValueError(f"the network is for {model.board_size}x{model.board_size} boards; "
                         f"{game} is {get_config(game).board_size}x{get_config(game).board_size}")
    # Every game is its own match from its own stream, all played at once on the compiled
    # kernel with one acting forward per step for the games still running (as the workers
    # act): the evaluator is a low-priority process, and batching makes it cheap enough to
    # keep its cadence next to busy workers. The sampling stream is a sibling of the games'.
    root = as_sequence(seed)
    chosen = layouts_of_games(game, games, layouts)
    matches = [KernelMatch(game, opponent, child(root, GAMES, g), start_layout=chosen[g],
                           recent_cells=model.recent_cells)
               for g in range(games)]
    played = [m.episode_layout for m in matches]
    act = network_actor(model, generator(root, ACTING), greedy=mode.startswith("greedy"))
    reports = play_once_each(matches, act, action_filter=mode.endswith("+filter"),
                             on_game=on_game)
    count = lambda key, value: sum(1 for r in reports if r[key] == value)  # noqa: E731
    return EvalResult(mode, games, count("result", "win"), count("result", "tie"),
                      count("result", "loss"), count("suicide", True),
                      float(np.mean([r["length"] for r in reports])),
                      float(np.mean([r["reward"] for r in reports])),
                      count("suicide_blast", True), get_config(game).name,
                      layout_counts(played, reports))


def layouts_of_games(game: str, games: int, layouts: str) -> list[str | None]:
    """Each evaluation game's start layout: None (as the game draws it) for ``natural`` and
    for games that draw no corners; else the layouts in turn."""
    cfg = get_config(game)
    if layouts == "natural" or not draws_start_layouts(cfg):
        return [None] * games
    return [START_LAYOUTS[g % len(START_LAYOUTS)] for g in range(games)]


def layout_counts(layouts: list[str | None], reports: list[dict]
                  ) -> tuple[tuple[str, int, int, int, int], ...]:
    """``(layout, games, wins, ties, losses)`` for each layout that was played (pure)."""
    out = []
    for name in START_LAYOUTS:
        results = [r["result"] for lay, r in zip(layouts, reports) if lay == name]
        if results:
            out.append((name, len(results), results.count("win"), results.count("tie"),
                        results.count("loss")))
    return tuple(out)


def play_once_each(matches: list[KernelMatch], act, action_filter: bool = False,
                   on_game: Callable[[], None] | None = None) -> list[dict]:
    """Play every match's next episode to its end, in lockstep, and return the episodes'
    reports in match order. ``act(x, games[, allowed])`` is a `workers.rollout.BatchActor`;
    with ``action_filter`` it is given each game's allowed actions and must keep to them."""
    n = matches[0].config.board_size
    planes = torch.zeros((len(matches), n, n, matches[0].planes)).permute(0, 3, 1, 2)
    buffer = planes.numpy()
    reports: list[dict | None] = [None] * len(matches)
    active = list(range(len(matches)))
    while active:
        for k, g in enumerate(active):
            matches[g].features(buffer[k])
        x = planes[:len(active)]
        if action_filter:
            allowed = np.stack([matches[g].allowed() for g in active])
            chosen = act(x, active, allowed)
        else:
            chosen = act(x, active)
        still = []
        for g, a in zip(active, chosen):
            _, report = matches[g].advance(int(a))
            if report is None:
                still.append(g)
            else:
                reports[g] = report
                if on_game is not None:
                    on_game()
        active = still
    return reports  # type: ignore[return-value]


def evaluate_checkpoint(checkpoint: str | Path, game: str, opponent: str, games: int,
                        seed: int = 0, modes: tuple[str, ...] = MODES,
                        on_game: Callable[[], None] | None = None, layouts: str = "natural"
                        ) -> tuple[int, list[EvalResult]]:
    """``(version, results)`` for a checkpoint file, checkpoint directory or run directory."""
    from parameter_server.checkpoint import load_weights

    torch.set_num_threads(1)
    version, weights = load_weights(Path(checkpoint))
    model = model_for_weights(weights)
    model.eval()
    return version, [evaluate_model(model, game, opponent, games, m, seed, on_game, layouts)
                     for m in modes]


def format_results(results: list[EvalResult]) -> str:
    """A small table: one row per mode."""
    lines = [f"{'policy':14s} {'games':>5s} {'win':>6s} {'tie':>6s} {'loss':>6s} "
             f"{'suicide':>8s} {'by blast':>8s} {'length':>7s}"]
    for r in results:
        lines.append(f"{r.mode:14s} {r.games:5d} {r.rate(r.wins):6.1%} {r.rate(r.ties):6.1%} "
                     f"{r.rate(r.losses):6.1%} {r.rate(r.suicides):8.1%} "
                     f"{r.rate(r.suicides_blast):8.1%} {r.mean_length:7.1f}")
    for r in results:
        if len(r.by_layout) > 1 or (r.by_layout and r.by_layout[0][1] != r.games):
            lines.append(f"{r.mode:14s} by start layout: " + ", ".join(
                f"{name} {wins}/{games} won ({ties} tied)"
                for name, games, wins, ties, _ in r.by_layout))
    lines.append("suicide: deaths caused by the learner's own bomb, its blast or its flames "
                 "(the paper's count); by blast: on the explosion step only")
    return "\n".join(lines)
