"""A demonstrator that teaches in the learner's own states (`TrainConfig.demonstrator_plays`,
DAgger's mixture): who plays each move, what is imitated, and the worker that puts it
together with a real planner and a real rule-based agent."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from workers.actors import LearnerPlays
from workers.config import TrainConfig
from workers.losses import planner_imitation_loss
from workers.model import build_model
from workers.rollout import Choices
from workers.worker import Worker

torch.set_num_threads(1)
NOWHERE = "tcp://127.0.0.1:9"  # play_and_learn never talks to the server
LEARNER_ACTION, TEACHER_ACTION = 1, 4


def _learner_that_always_plays(action: int) -> torch.nn.Module:
    model = build_model(8)
    with torch.no_grad():
        model.actor.weight.zero_()
        model.actor.bias.fill_(-30.0)
        model.actor.bias[action] = 30.0
    return model


class _Teacher:
    """Always chooses TEACHER_ACTION, and records what it was asked."""

    def __init__(self, soft: bool = False) -> None:
        self.asked: list[list[int]] = []
        self.soft = soft
        self.closed = False

    def __call__(self, features, games, allowed=None):
        self.asked.append(list(games))
        actions = [TEACHER_ACTION] * len(games)
        if not self.soft:
            return actions
        targets = np.full((len(games), 6), 0.1, dtype=np.float32)
        targets[:, TEACHER_ACTION] = 0.5
        return Choices(actions, targets)

    def close(self) -> None:
        self.closed = True


def _play(share: float, moves: int = 400, soft: bool = False, seed: int = 0):
    teacher = _Teacher(soft)
    actor = LearnerPlays(teacher, _learner_that_always_plays(LEARNER_ACTION), share,
                         np.random.default_rng(seed))
    x = torch.zeros((moves, 28, 8, 8))
    return actor, teacher, actor(x, list(range(moves)))


def test_the_teacher_plays_its_share_and_is_imitated_on_every_move():
    for share in (0.0, 0.3, 1.0):
        actor, teacher, chosen = _play(share)
        played = np.asarray(chosen.actions)
        assert set(played) <= {LEARNER_ACTION, TEACHER_ACTION}
        teacher_share = float((played == TEACHER_ACTION).mean())
        assert teacher_share == pytest.approx(share, abs=0.07)
        assert actor.played_by_learner == int((played == LEARNER_ACTION).sum())
        assert actor.moves == 400 and teacher.asked == [list(range(400))]
        # Whoever played, the target is the teacher's choice.
        np.testing.assert_array_equal(chosen.targets, np.eye(6, dtype=np.float32)[[4] * 400])


def test_a_teachers_soft_targets_are_kept_as_they_are():
    _, _, chosen = _play(0.0, moves=10, soft=True)
    assert list(chosen.actions) == [LEARNER_ACTION] * 10
    assert chosen.targets[0, TEACHER_ACTION] == pytest.approx(0.5)
    assert chosen.targets[0, 0] == pytest.approx(0.1)


def test_the_learner_plays_within_the_action_filter():
    teacher = _Teacher()
    actor = LearnerPlays(teacher, _learner_that_always_plays(LEARNER_ACTION), 0.0,
                         np.random.default_rng(1))
    allowed = np.ones((50, 6), dtype=bool)
    allowed[:, LEARNER_ACTION] = False  # the learner's favourite is forbidden
    chosen = actor(torch.zeros((50, 28, 8, 8)), list(range(50)), allowed)
    assert LEARNER_ACTION not in chosen.actions
    actor.close()
    assert teacher.closed


def _worker(**changes) -> Worker:
    cfg = TrainConfig(envs_per_worker=3, t_max=12, rollouts=8, depth=3, **changes)
    return Worker(cfg, "demonstrator", "d", NOWHERE, seed=7)


@pytest.mark.parametrize("teacher", [{}, {"demonstrator_agent": "rule-based"}],
                         ids=["planner", "rule-based"])
def test_a_learner_driven_demonstrator_imitates_its_teacher_not_the_moves_played(teacher):
    worker = _worker(demonstrator_plays=0.0, imitation_replay=1, **teacher)
    assert isinstance(worker.act, LearnerPlays)
    segments, _, stats = worker.play_and_learn()
    targets = np.concatenate([s.targets for s in segments])
    actions = np.concatenate([s.actions for s in segments])
    assert set(np.unique(targets)) == {0.0, 1.0} and (targets.sum(1) == 1).all()
    taught = targets.argmax(1)
    # An untrained learner plays about uniformly: it and the teacher disagree on many moves.
    assert (taught != actions).mean() > 0.3
    assert worker.act.played_by_learner == worker.act.moves == len(actions)
    logits = worker.model(torch.from_numpy(np.concatenate([s.features for s in segments])
                                           )).logits.detach()
    expected = planner_imitation_loss(logits, torch.from_numpy(taught))
    assert stats.imitation == pytest.approx(float(expected), rel=1e-4)
    assert stats.imitated == 1.0
    # Replay keeps the teacher's choices too.
    worker.replay.add(segments)
    np.testing.assert_array_equal(worker.replay.targets[:worker.replay.size].argmax(1), taught)
    worker.close()


def test_the_papers_demonstrator_plays_every_move_itself():
    worker = _worker()
    assert not isinstance(worker.act, LearnerPlays)
    segments, _, _ = worker.play_and_learn()
    assert all(s.targets is None for s in segments)  # the targets are the actions played
    worker.close()


def test_the_share_is_checked():
    with pytest.raises(ValueError, match="demonstrator_plays"):
        TrainConfig(demonstrator_plays=1.5)
    with pytest.raises(ValueError, match="demonstrator_plays"):
        TrainConfig(demonstrator_plays=-0.1)
    with pytest.raises(ValueError, match="imitation_coef"):
        TrainConfig(demonstrator_plays=0.5, imitation_coef=0.0)
    with pytest.raises(ValueError, match="share"):
        LearnerPlays(_Teacher(), build_model(8), 2.0, np.random.default_rng(0))


@pytest.mark.parametrize("settings", [
    {}, {"demonstrator_agent": "rule-based"}, {"imitation_target": "visits"},
    {"imitation_gate": "margin"}, {"demonstrator_plays": 0.5},
    {"demonstrator_plays": 0.5, "demonstrator_agent": "rule-based"}],
    ids=["planner", "rule-based", "visits", "gate", "half-learner", "half-learner-agent"])
def test_the_config_says_which_demonstrators_hand_back_targets(settings):
    # The update takes its soft loss where `TrainConfig.soft_imitation` says so; the actors
    # decide on their own whether to hand back targets. The two must agree, or the update
    # fails for want of targets (or imitates the moves played instead of the teacher's).
    worker = _worker(**settings)
    segments, _, _ = worker.play_and_learn()
    assert worker.config.soft_imitation == all(s.targets is not None for s in segments)
    assert worker.config.soft_imitation == any(s.targets is not None for s in segments)
    worker.close()
