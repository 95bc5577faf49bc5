"""A trained network as a player: ``policy:RUN_DIR_OR_CHECKPOINT[:greedy|sample]``.

The argument is a checkpoint file, a ``checkpoints/`` directory or a run directory (its
newest checkpoint when the agent is built: a frozen copy, which later checkpoints do not
change), then optionally ``:greedy`` (the most likely action, the default) or ``:sample``
(drawn from the actor head's probabilities with the agent's seeded generator, so a game
replays exactly). The agent sees only its observation, as the A3C workers do: a
`env.features.FeatureEncoder` turns it into the 28 planes (29 for a network trained with
``recent_cells``, which its first convolution shows), tracking the other agents' abilities,
and its own last cells, over the game. It works for `pi-a3c play`, `record`,
`eval --opponent` and as a training opponent (``--opponent policy:...``: self-play against a
frozen copy)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from env.agents.base import Agent
from env.config import GameConfig
from env.features import FeatureEncoder

from .model import ActorCritic, model_for_weights

MODES = ("greedy", "sample")

# Games build their agents afresh (env.play builds one per game): keep each loaded network,
# keyed by the checkpoint file and its modification time, so a match loads it once.
_MODELS: dict[tuple[str, int], tuple[int, ActorCritic]] = {}


def parse_argument(argument: str | None) -> tuple[str, str]:
    """``(path, mode)`` from ``"runs/x"``, ``"runs/x:sample"`` or ``"ckpt.pt:greedy"``."""
    if not argument:
        raise ValueError("agent 'policy' needs a checkpoint: policy:RUN_DIR_OR_CHECKPOINT"
                         "[:greedy|sample]")
    path, sep, mode = argument.rpartition(":")
    if sep and mode in MODES:
        return path, mode
    if sep and mode in ("sampled", "stochastic"):
        return path, "sample"
    return argument, "greedy"


def load_policy(path: str | Path) -> tuple[int, ActorCritic, Path]:
    """``(version, network, checkpoint file)`` of a checkpoint, run or checkpoints directory."""
    from parameter_server.checkpoint import load_weights, resolve_checkpoint

    try:
        file = resolve_checkpoint(Path(path))
    except FileNotFoundError as e:
        raise ValueError(f"agent 'policy': {e}") from None
    key = (str(file.resolve()), file.stat().st_mtime_ns)
    if key not in _MODELS:
        version, weights = load_weights(file)
        model = model_for_weights(weights)
        model.eval()
        _MODELS[key] = (version, model)
    version, model = _MODELS[key]
    return version, model, file


class PolicyAgent(Agent):
    """Acts with a trained actor-critic network on its own observations."""

    name = "policy"

    def __init__(self, model: ActorCritic, mode: str = "greedy", seed: int | None = None,
                 source: str = "", version: int = -1) -> None:
        if mode not in MODES:
            raise ValueError(f"policy mode must be one of {MODES}, got {mode!r}")
        super().__init__(seed)
        self.model = model
        self.mode = mode
        self.source = source
        self.version = version
        self.encoder: FeatureEncoder | None = None

    def init_agent(self, agent_id: int, config: GameConfig) -> None:
        if config.board_size != self.model.board_size:
            n = self.model.board_size
            raise ValueError(f"policy {self.source}: the network is for {n}x{n} boards; "
                             f"{config.name} is {config.board_size}x{config.board_size}")
        super().init_agent(agent_id, config)
        self.encoder = FeatureEncoder(config, agent_id, recent_cells=self.model.recent_cells)

    def reset(self) -> None:
        if self.encoder is not None:
            self.encoder.reset()

    def probabilities(self, observation: dict[str, Any]) -> np.ndarray:
        """The actor head's action probabilities for this observation (float64, sums to 1)."""
        if self.encoder is None:
            raise ValueError("init_agent(agent_id, config) must be called before act")
        x = torch.from_numpy(self.encoder.encode(observation))[None]
        with torch.no_grad():
            logits = self.model(x).logits[0]
        probs = torch.softmax(logits.double(), 0).numpy()
        return probs / probs.sum()

    def act(self, observation: dict[str, Any], state=None) -> int:
        return self.choose(self.probabilities(observation))

    def choose(self, probs: np.ndarray) -> int:
        """The action this agent's mode takes from ``probs`` (`probabilities` of one
        observation): for a caller that also wants the probabilities, since encoding an
        observation twice would count its cell twice in the recent-cells plane."""
        if self.mode == "greedy":
            return int(np.argmax(probs))
        return int(self.rng.choice(len(probs), p=probs))

    def __repr__(self) -> str:
        return f"PolicyAgent({self.source}:{self.mode}, version={self.version}, seed={self._seed})"


def make_policy_agent(argument: str | None, seed: int | None) -> PolicyAgent:
    """Factory registered as ``policy`` (by importing `workers`)."""
    path, mode = parse_argument(argument)
    version, model, file = load_policy(path)
    return PolicyAgent(model, mode, seed, str(file), version)


__all__ = ["MODES", "PolicyAgent", "load_policy", "make_policy_agent", "parse_argument"]
