"""`pi-a3c analyze network`: how much of a trained network still responds to the board.

A ReLU unit that is off for every state passes no gradient; once every dense unit (or every
channel of a convolution) is so, the network's output is one constant and it cannot learn
again (`workers.model.network_health`, docs/training.md). This plays a random learner's
games against an opponent, keeps the states, and reports for the network of a run (or a
checkpoint) the share of each convolution's channels and of the dense units that are on
for at least one state, the dense units whose output varies over the states, the logits'
spread, and the greedy action shares over those states."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


@dataclass(frozen=True)
class NetworkReport:
    source: str
    version: int
    channels_on: tuple[float, ...]
    """Per convolution: the share of its channels on for at least one state."""
    dense_on: int
    responsive: int
    units: int
    logit_spread: float
    greedy_shares: tuple[float, ...]
    states: int

    def line(self) -> str:
        layers = ", ".join(f"conv{i} {share:.0%}" for i, share in enumerate(self.channels_on))
        shares = " ".join(f"{s:.2f}" for s in self.greedy_shares)
        verdict = "responds" if self.responsive else "DOES NOT RESPOND to the board"
        return (f"{self.source} (version {self.version}, {self.states} states): {verdict}; "
                f"channels ever on {layers}; dense units ever on {self.dense_on}/{self.units}, "
                f"varying {self.responsive}/{self.units}; logit spread "
                f"{self.logit_spread:.3g}; greedy actions (stop up down left right bomb) "
                f"{shares}")


def game_states(count: int, opponent: str, game: str, seed: int,
                recent_cells: bool) -> torch.Tensor:
    """The planes of ``count`` states of a uniformly random learner's games."""
    from workers.rollout import KernelMatch

    match = KernelMatch(game, opponent, np.random.SeedSequence(seed), recent_cells=recent_cells)
    rng = np.random.default_rng(seed)
    states = []
    for _ in range(count):
        states.append(match.features().copy())
        match.advance(int(rng.integers(6)))
    return torch.from_numpy(np.stack(states))


def network_report(source: str | Path, count: int = 2000, opponent: str = "rule-based",
                   game: str = "mini", seed: int = 0) -> NetworkReport:
    """The report of the newest checkpoint of ``source`` (a run, checkpoints directory or
    checkpoint file) over ``count`` states."""
    from workers.model import health_of
    from workers.policy_agent import load_policy

    from env import get_config

    version, model, _ = load_policy(source)
    n = get_config(game).board_size
    if model.board_size != n:
        raise ValueError(f"{source}: its network plays a {model.board_size}x{model.board_size} "
                         f"board, {game} is {n}x{n}")
    x = game_states(count, opponent, game, seed, model.recent_cells)
    channels = []
    with torch.no_grad():
        h = x
        for layer in model.conv:
            h = layer(h)  # (a ReLU works in place on its convolution's new output only)
            if not isinstance(layer, torch.nn.Conv2d):  # its nonlinearity: "on" is above 0
                channels.append(float((h > 0).any(dim=(0, 2, 3)).float().mean()))
        dense = model.dense_act(model.dense(h.flatten(1)))
        logits = model.actor(dense)
    health = health_of(dense, logits)
    greedy = logits.argmax(1).numpy()
    shares = np.bincount(greedy, minlength=6) / len(greedy)
    return NetworkReport(str(source), version, tuple(channels), int((dense > 0).any(0).sum()),
                         health.responsive, health.units, health.logit_spread,
                         tuple(float(s) for s in shares), count)
