"""Compiling before the clock starts: one tiny offline update of every role a run has.

The game, the rule-based agent and the planner's search are numba-compiled, and numba
caches what it compiles on disk (beside the sources). On a cold cache (a fresh install, a
new checkout or worktree, an edited kernel) the first process to call a kernel compiles it,
a minute or more on a busy 2-core machine, and a run's workers would do that inside the
run's time budget: a 45 s run on a cold cache was measured making no frame at all, and two
variants of an experiment started from different checkouts would not get the same budget.
`warm_up_run` makes every kernel a run's processes call before the budget's clock starts
(`pi-a3c train` calls it in a process of its own first); with a warm cache it only loads
them, in about a second.
"""
from __future__ import annotations

import time

from ..config import TrainConfig

NOWHERE = "tcp://127.0.0.1:9"
"""A worker warmed here never talks to a server (`Worker.play_and_learn` is offline)."""


def warm_up_config(config: TrainConfig) -> TrainConfig:
    """The run's settings made as small as its code paths allow: one game per worker, two
    steps per segment, two simulations per search, planned in this process (a planner
    service's own processes warm themselves up), no run directory, budget or evaluation."""
    return config.replace(envs_per_worker=1, t_max=2, rollouts=min(config.rollouts, 2),
                          hot_rollouts=None, planner=None, planner_keys=None, run_dir=None,
                          resume=None, init_from=None, duration_s=None, max_frames=None,
                          eval_every_s=0.0)


def warm_up_run(config: TrainConfig) -> float:
    """Play one update's worth, without a server, for each role of the run (an A3C worker
    when it has one, a demonstrator when it has one), so that everything they and the
    evaluator compile is compiled, or loaded from numba's cache; returns the seconds taken.
    The evaluator plays the A3C worker's games (greedy or sampled network, the same kernels),
    so a run of demonstrators alone still warms an A3C worker for it."""
    from ..worker import Worker

    started = time.perf_counter()
    small = warm_up_config(config)
    roles = ["a3c"] + (["demonstrator"] if config.demonstrators else [])
    for role in roles:
        with Worker(small, role, f"warm-up-{role}", NOWHERE, seed=0, log=lambda line: None
                    ) as worker:
            worker.play_and_learn()
    return time.perf_counter() - started


__all__ = ["warm_up_config", "warm_up_run"]
