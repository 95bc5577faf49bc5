"""Compiling before the clock (`workers.launch.warm`): the warm-up plays each role's code paths
with the run's own settings, made small, and the supervisor runs it before the budget
starts, going on without it when it fails or hangs."""
from __future__ import annotations

import pytest

from workers.config import TrainConfig
from workers.launch import supervisor
from workers.launch.supervisor import Supervisor
from workers.launch.warm import warm_up_config, warm_up_run


def test_the_warm_up_keeps_the_code_paths_and_shrinks_the_rest():
    run = TrainConfig(opponent="rule-based", demonstrators=2, rollouts=150, hot_rollouts=75,
                      rollout_policy="rule-based", recent_cells=True, imitation_replay=4,
                      demonstrator_plays=0.5, envs_per_worker=16, duration_s=1800.0,
                      eval_every_s=120.0, planner="tcp://127.0.0.1:5999", run_dir="runs/x")
    small = warm_up_config(run)
    for kept in ("opponent", "rollout_policy", "recent_cells", "imitation_replay",
                 "demonstrator_plays", "game", "demonstrators"):
        assert getattr(small, kept) == getattr(run, kept), kept
    assert (small.envs_per_worker, small.t_max, small.rollouts) == (1, 2, 2)
    assert small.planner is None and small.hot_rollouts is None  # planned in-process
    assert small.duration_s is None and small.run_dir is None and small.eval_every_s == 0


@pytest.mark.parametrize("changes", [
    {"demonstrators": 1, "rollout_policy": "rule-based", "recent_cells": True},
    {"demonstrators": 1, "demonstrator_agent": "rule-based", "opponent": "rule-based"},
    {"demonstrators": 0},
], ids=["search", "rule-based-demonstrator", "a3c-only"])
def test_a_warm_up_plays_every_role_offline(changes):
    assert warm_up_run(TrainConfig(**changes)) > 0.0


def test_a_warm_up_that_overruns_is_reported_and_the_run_goes_on(tmp_path, monkeypatch):
    said = []
    run = Supervisor(TrainConfig(run_dir=str(tmp_path / "run"), workers=1, demonstrators=0),
                     echo=said.append)
    run.logs.mkdir(parents=True)
    monkeypatch.setattr(supervisor, "WARM_UP_TIMEOUT_S", 0.01)
    run._warm_up()  # returns: the process is stopped, not waited for
    assert said and said[0].startswith("warm-up: not done in 0 s; starting without it")
