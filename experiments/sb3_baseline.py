"""The baseline a user would reach for: stable-baselines3's PPO on the Gymnasium env
(``pip install -e '.[sb3]'``; docs/ecosystem.md has the recipe).

* `PlanesExtractor`: SB3 features extractor for the env's ``Box(0, 1, (28, n, n), float32)``
  planes, the paper's trunk (4 conv layers of 32 3x3 filters, a dense layer of 128, ReLU).
  ``CnnPolicy`` alone fails on them: its NatureCNN asserts a uint8 image, and SB3's env
  checker guesses a (28, 8, 8) box is channels-last (its smallest side is last). The planes
  are channels-first already and scaled to [0, 1], so nothing is transposed or divided.
* `RECIPE` / `make_ppo`: PPO with that extractor, the actor and critic heads straight on
  its 128 features (the project's network, trained by PPO), settings for a 2-core machine.
* `SB3Network`: an SB3 policy as the project's network (``model(x).logits``), so
  `workers.evaluate.evaluate_model` evaluates it exactly as it evaluates an A3C run: greedy
  and sampled, fresh games from the same seeds, the learner's seat and start corner drawn
  per game on the compiled kernel.
* `train_sb3`: a training run on a wall-clock budget that leaves what `pi-a3c summarize`
  and `plot` read: ``eval.csv`` (an evaluation every ``eval_every_s`` of training time and
  a final one, in the evaluator's columns), ``metrics.csv`` (time and frame counters),
  ``episodes.csv`` (the learner's training episodes with their outcomes) and ``FINISHED``,
  plus the SB3 model (``sb3-ppo.zip``). Put it under an experiment directory
  (``EXP/sb3-ppo/seed-S``) and it is one more variant there.

Training time excludes the evaluations (the clock stops while one plays); the project's
evaluator instead runs beside training in its own low-priority process.
"""
from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any, Callable

import gymnasium
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
from torch import nn

from env.config import get_config
from workers.model import CONV_FILTERS, CONV_LAYERS, HIDDEN, NetOutput

VEC_ENVS = {"subproc": SubprocVecEnv, "dummy": DummyVecEnv}
MODEL_FILE = "sb3-ppo.zip"
RUN_CONFIG = "sb3.json"
METRICS_COLUMNS = ("time", "uptime_s", "total_uptime_s", "version", "charts/frames",
                   "charts/updates", "a3c/frames")
EPISODE_COLUMNS = ("time", "version", "role", "worker_id", "reward", "length", "result",
                   "suicide", "frames", "suicide_blast")
LEARNER_ROLE = "a3c"
"""The role the learner's training episodes are written under: the role `pi-a3c
summarize` and `plot` read as the learning agent's (here it is PPO's, not A3C's)."""


class PlanesExtractor(BaseFeaturesExtractor):
    """The paper's trunk on the env's ``[28, n, n]`` planes: 4 conv layers (32 filters,
    3x3, stride 1, padding 1), a dense layer of ``features_dim`` (128), ReLU after each."""

    def __init__(self, observation_space: gymnasium.spaces.Box,
                 features_dim: int = HIDDEN) -> None:
        shape = observation_space.shape
        if len(shape) != 3 or shape[1] != shape[2]:
            raise ValueError(f"PlanesExtractor needs [planes, n, n] observations, got {shape}")
        super().__init__(observation_space, features_dim)
        layers: list[nn.Module] = []
        channels = shape[0]
        for _ in range(CONV_LAYERS):
            layers += [nn.Conv2d(channels, CONV_FILTERS, 3, stride=1, padding=1), nn.ReLU()]
            channels = CONV_FILTERS
        self.trunk = nn.Sequential(*layers, nn.Flatten(),
                                   nn.Linear(CONV_FILTERS * shape[1] * shape[2], features_dim),
                                   nn.ReLU())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.trunk(observations)


RECIPE: dict[str, Any] = {
    "policy": "CnnPolicy",
    "policy_kwargs": {"features_extractor_class": PlanesExtractor,
                      "features_extractor_kwargs": {"features_dim": HIDDEN},
                      "net_arch": [], "normalize_images": False},
    "n_steps": 128,
    "batch_size": 256,
    "n_epochs": 4,
    "learning_rate": 2.5e-4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.01,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
}
"""PPO's settings here (docs/ecosystem.md): SB3's defaults but for the extractor, heads on
its features (``net_arch=[]``), 128 steps per env per rollout (8 envs: 1,024-step rollouts
in 4 minibatches), 4 epochs, and an entropy bonus of 0.01 as in the project's A3C."""


def make_env(game: str = "mini", opponent: str = "static", max_steps: int | None = None
             ) -> gymnasium.Env:
    """One training env: the learner's seat drawn every episode, as the A3C workers'."""
    from env.adapters.gym import PommermanGymEnv

    return PommermanGymEnv(config=game, opponent=opponent, learner="random",
                           max_steps=max_steps)


def make_vec(game: str, opponent: str, n_envs: int, seed: int, vec: str = "subproc",
             max_steps: int | None = None):
    """SB3's vector env of ``n_envs`` `make_env` games, each behind SB3's ``Monitor`` (which
    logs the env's learner outcome and suicide flag per episode)."""
    if vec not in VEC_ENVS:
        raise ValueError(f"vec must be one of {sorted(VEC_ENVS)}, got {vec!r}")
    if n_envs < 1:
        raise ValueError(f"n_envs must be at least 1, got {n_envs}")
    return make_vec_env(make_env, n_envs=n_envs, seed=seed, vec_env_cls=VEC_ENVS[vec],
                        env_kwargs={"game": game, "opponent": opponent, "max_steps": max_steps},
                        monitor_kwargs={"info_keywords": ("outcome", "suicide")})


def make_ppo(env: Any, seed: int, **overrides: Any) -> PPO:
    """PPO with `RECIPE` (any setting overridden by keyword) on ``env``."""
    settings = {**RECIPE, **overrides}
    policy = settings.pop("policy")
    return PPO(policy, env, seed=seed, device="cpu", verbose=0, **settings)


class SB3Network(nn.Module):
    """An SB3 actor-critic policy behind the project's network interface: ``forward(x)``
    gives `NetOutput` (action logits, values) for ``[B, 28, n, n]`` planes."""

    recent_cells = False  # the Gymnasium env's 28 planes

    def __init__(self, policy: Any, board_size: int) -> None:
        super().__init__()
        self.policy = policy
        self.board_size = board_size

    def forward(self, x: torch.Tensor) -> NetOutput:
        features = self.policy.extract_features(x, self.policy.pi_features_extractor)
        if isinstance(features, tuple):  # separate actor and critic extractors
            pi_features, vf_features = features
        else:
            pi_features = vf_features = features
        latent_pi = self.policy.mlp_extractor.forward_actor(pi_features)
        latent_vf = self.policy.mlp_extractor.forward_critic(vf_features)
        logits = self.policy.action_net(latent_pi)
        value = self.policy.value_net(latent_vf).squeeze(1)
        return NetOutput(logits.float(), value.float(), None)


def evaluate_sb3(model: PPO, game: str, opponent: str, games: int, seed: int,
                 modes: tuple[str, ...] = ("greedy", "sampled"), layouts: str = "natural"
                 ) -> list[Any]:
    """`workers.evaluate.evaluate_model` of the PPO policy, one result per mode;
    ``layouts`` as the evaluator's ``eval_layouts`` (``stratified``: every start layout in
    equal shares)."""
    from workers.evaluate import evaluate_model

    net = SB3Network(model.policy, get_config(game).board_size)
    net.eval()
    model.policy.set_training_mode(False)
    return [evaluate_model(net, game, opponent, games, mode, seed, layouts=layouts)
            for mode in modes]


def _append_csv(path: Path, columns: tuple[str, ...], rows: list[dict[str, Any]]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        if new:
            writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in columns})


class _Budget(BaseCallback):
    """Stops PPO when its training time (wall time less the evaluations) reaches the
    budget; evaluates every ``eval_every_s`` of it; records the learner's episodes."""

    def __init__(self, run: "_Run") -> None:
        super().__init__()
        self.run = run

    def _on_step(self) -> bool:
        run = self.run
        for info in self.locals.get("infos", ()):
            if "episode" in info:  # Monitor's, at an episode's end
                run.episode(info, self.num_timesteps)
        if run.training_s() >= run.duration_s:
            return False  # the budget is spent: the final evaluation follows
        if run.eval_every_s > 0 and run.training_s() >= run.next_eval_s:
            run.evaluate(self.num_timesteps)
        return True

    def _on_rollout_end(self) -> None:
        self.run.metrics(self.num_timesteps)


class _Run:
    """The state of one `train_sb3` run (its clock, files and model)."""

    def __init__(self, run_dir: Path, model: PPO, game: str, opponent: str, seed: int,
                 duration_s: float, eval_every_s: float, eval_games: int,
                 log: Callable[[str], None]) -> None:
        self.run_dir, self.model, self.game, self.opponent = run_dir, model, game, opponent
        self.seed, self.duration_s = seed, duration_s
        self.eval_every_s, self.eval_games, self.log = eval_every_s, eval_games, log
        self.eval_layouts = "natural"
        self.started = time.monotonic()
        self.eval_spent = 0.0
        self.next_eval_s = eval_every_s
        self.rounds = 0

    def training_s(self) -> float:
        return time.monotonic() - self.started - self.eval_spent

    def updates(self) -> int:
        return int(getattr(self.model, "_n_updates", 0))

    def counters(self, frames: int) -> dict[str, Any]:
        return {"time_s": self.training_s(), "frames": frames, "a3c_frames": frames,
                "demonstrator_frames": None, "updates": self.updates(),
                "a3c_updates": self.updates(), "demonstrator_updates": None}

    def evaluate(self, frames: int, final: bool = False) -> list[dict[str, Any]]:
        from workers.launch.eval_loop import EVAL_FILE, append_rows, eval_rows, eval_seed

        t0 = time.monotonic()
        seed = eval_seed(self.seed, self.rounds)
        counters = self.counters(frames)
        results = evaluate_sb3(self.model, self.game, self.opponent, self.eval_games, seed,
                               layouts=self.eval_layouts)
        self.model.policy.set_training_mode(True)
        rows = eval_rows(self.updates(), counters, results, seed, time.monotonic() - t0, final)
        append_rows(self.run_dir / EVAL_FILE, rows)
        self.rounds += 1
        self.eval_spent += time.monotonic() - t0
        self.next_eval_s = self.training_s() + self.eval_every_s
        self.log(f"sb3: {frames} frames, {counters['time_s']:.0f} s: " + ", ".join(
            f"{r['mode']} win {r['win_rate']:.0%} suicide {r['suicide_rate']:.0%}"
            for r in rows) + f" ({rows[0]['eval_s']:.1f} s)")
        return rows

    def metrics(self, frames: int) -> None:
        up = self.training_s()
        _append_csv(self.run_dir / "metrics.csv", METRICS_COLUMNS, [{
            "time": time.time(), "uptime_s": up, "total_uptime_s": up,
            "version": self.updates(), "charts/frames": frames,
            "charts/updates": self.updates(), "a3c/frames": frames}])

    def episode(self, info: dict[str, Any], frames: int) -> None:
        ep = info["episode"]
        _append_csv(self.run_dir / "episodes.csv", EPISODE_COLUMNS, [{
            "time": time.time(), "version": self.updates(), "role": LEARNER_ROLE,
            "worker_id": 0, "reward": float(ep["r"]), "length": int(ep["l"]),
            "result": info.get("outcome", ""), "suicide": int(bool(info.get("suicide"))),
            "frames": frames, "suicide_blast": ""}])


def train_sb3(run_dir: str | Path, game: str = "mini", opponent: str = "static", seed: int = 1,
              duration_s: float = 900.0, eval_every_s: float = 120.0, eval_games: int = 30,
              n_envs: int = 8, vec: str = "dummy", max_steps: int | None = None,
              threads: int | None = None, eval_layouts: str = "natural",
              log: Callable[[str], None] = print, **overrides: Any) -> dict[str, Any]:
    """Train PPO (`RECIPE`, ``overrides`` on top) for ``duration_s`` seconds of training
    time into ``run_dir`` (see the module docstring); returns what ``FINISHED`` holds.
    ``vec``: ``dummy`` (SB3's in-process vector env: the envs step in turn) or ``subproc``
    (one process per env). ``threads``: torch threads, 1 by default as every A3C worker
    has (on the shared 2-core VM 2 threads made PPO 4x slower, `benchmarks/bench_sb3.py`). ``eval_layouts``: the evaluator's setting of that name
    (``stratified``: every start layout in equal shares)."""
    run_dir = Path(run_dir)
    if (run_dir / "FINISHED").exists() or (run_dir / "eval.csv").exists():
        raise ValueError(f"{run_dir} holds a run already; give a new directory")
    if duration_s <= 0 or eval_games < 1:
        raise ValueError("need duration_s > 0 and eval_games >= 1")
    from workers.evaluate import LAYOUT_CHOICES

    if eval_layouts not in LAYOUT_CHOICES:
        raise ValueError(f"eval_layouts must be one of {LAYOUT_CHOICES}, got {eval_layouts!r}")
    run_dir.mkdir(parents=True, exist_ok=True)
    settings = {"game": game, "opponent": opponent, "seed": seed, "duration_s": duration_s,
                "eval_every_s": eval_every_s, "eval_games": eval_games, "n_envs": n_envs,
                "vec": vec, "max_steps": max_steps, "threads": threads,
                "eval_layouts": eval_layouts,
                "ppo": {k: (v if k != "policy_kwargs" else repr(v))
                        for k, v in {**RECIPE, **overrides}.items()}}
    if threads is None:
        threads = 1
    settings["threads"] = threads
    (run_dir / RUN_CONFIG).write_text(json.dumps(settings, indent=2, default=str))
    torch.set_num_threads(threads)
    env = make_vec(game, opponent, n_envs, seed, vec, max_steps)
    try:
        model = make_ppo(env, seed, **overrides)
        run = _Run(run_dir, model, game, opponent, seed, duration_s, eval_every_s, eval_games,
                   log)
        run.eval_layouts = eval_layouts
        model.learn(total_timesteps=2**62, callback=_Budget(run))
        frames = int(model.num_timesteps)
        run.metrics(frames)
        final = run.evaluate(frames, final=True)
        model.save(run_dir / MODEL_FILE)
    finally:
        env.close()
    done = {"training_s": run.training_s(), "frames": frames, "updates": run.updates(),
            "eval_s": run.eval_spent, "wall_s": time.monotonic() - run.started,
            "final": {r["mode"]: {"win_rate": r["win_rate"], "suicide_rate": r["suicide_rate"],
                                  "tie_rate": r["tie_rate"]} for r in final}}
    (run_dir / "FINISHED").write_text(json.dumps(done, indent=2))
    return done


__all__ = ["PlanesExtractor", "RECIPE", "SB3Network", "evaluate_sb3", "make_env", "make_ppo",
           "make_vec", "train_sb3"]
