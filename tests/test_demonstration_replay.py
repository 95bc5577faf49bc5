"""Demonstration replay (`workers.replay`, `TrainConfig.imitation_replay`): the ring of
imitated frames, the replayed update's gradient, and a real demonstrator against a real
server pushing its replayed updates (no frames) after each of its own."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tests.test_worker_server import FAST, ServerThread
from workers.config import TrainConfig
from workers.model import build_model, initial_weights, set_weights
from workers.replay import DemonstrationReplay, imitation_targets
from workers.rollout import Segment
from workers.update import UpdateStats, compute_replay_gradients
from workers.worker import Worker

PLANES = (28, 8, 8)


def _segment(first: int, actions, targets=None) -> Segment:
    """A segment whose frame t has every plane filled with ``first + t`` (to tell frames
    apart after they are stored)."""
    n = len(actions)
    features = np.broadcast_to(np.arange(first, first + n, dtype=np.float32)[:, None, None, None],
                               (n, *PLANES)).copy()
    return Segment(features=features, actions=np.asarray(actions, dtype=np.int64),
                   rewards=np.zeros(n, np.float32), first_step=0, done=False,
                   next_features=None, targets=targets)


def _stored(replay: DemonstrationReplay) -> list[int]:
    return sorted(int(f[0, 0, 0]) for f in replay.features[:replay.size])


def test_targets_are_one_hot_actions_or_the_segments_own_soft_or_gated_rows():
    assert imitation_targets(_segment(0, [2, 5])).tolist() == [[0, 0, 1, 0, 0, 0],
                                                               [0, 0, 0, 0, 0, 1]]
    soft = np.array([[0.5, 0.5, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]], np.float32)
    assert np.array_equal(imitation_targets(_segment(0, [0, 1], soft)), soft)


def test_the_ring_keeps_the_last_imitated_frames_and_skips_gated_out_ones():
    replay = DemonstrationReplay(5, PLANES, np.random.default_rng(0))
    replay.add([_segment(0, [1, 2, 3])])
    assert (replay.size, _stored(replay)) == (3, [0, 1, 2])
    gated = np.zeros((4, 6), np.float32)
    gated[[0, 2], 4] = 1.0  # frames 10 and 12 were imitated, 11 and 13 failed the gate
    replay.add([_segment(10, [4, 0, 4, 0], gated), _segment(20, [1, 1])])
    assert (replay.size, replay.added) == (5, 7)
    assert _stored(replay) == [2, 10, 12, 20, 21]  # 0 and 1, the oldest, overwritten
    by_frame = {int(f[0, 0, 0]): t for f, t in zip(replay.features, replay.targets)}
    assert by_frame[12].tolist() == [0, 0, 0, 0, 1, 0] and by_frame[20].argmax() == 1
    replay.add([_segment(100, list(range(6)) * 2)])  # more than the capacity at once
    assert _stored(replay) == [107, 108, 109, 110, 111]
    assert replay.added == 19  # every frame counted, only the survivors written
    replay.add([_segment(200, [0])])  # the ring goes on from where the whole write ends
    assert _stored(replay) == [108, 109, 110, 111, 200]


def test_a_sample_draws_distinct_stored_frames_with_their_targets():
    replay = DemonstrationReplay(50, PLANES, np.random.default_rng(1))
    with pytest.raises(ValueError, match="empty"):
        replay.sample(4)
    replay.add([_segment(0, [t % 6 for t in range(30)])])
    features, targets, allowed = replay.sample(12)
    frames = features[:, 0, 0, 0].astype(int)
    assert len(set(frames.tolist())) == 12
    assert [int(t.argmax()) for t in targets] == [f % 6 for f in frames]
    assert allowed.all()  # no filter: every action allowed
    assert len(replay.sample(100)[0]) == 30


def test_behind_the_filter_a_frame_keeps_its_mask_and_the_replayed_policy_is_masked():
    # Frame t allowed only t % 6 and (t + 1) % 6; the target is t % 6. The masks come back
    # with their frames, and the replayed loss is the cross-entropy of the masked policy
    # (a forbidden action's logit has no gradient).
    n = 24
    seg = _segment(0, [t % 6 for t in range(n)])
    mask = np.zeros((n, 6), bool)
    mask[np.arange(n), np.arange(n) % 6] = mask[np.arange(n), (np.arange(n) + 1) % 6] = True
    seg = dataclasses.replace(seg, allowed=mask)
    replay = DemonstrationReplay(100, PLANES, np.random.default_rng(3))
    replay.add([seg])
    features, targets, allowed = replay.sample(n)
    frames = features[:, 0, 0, 0].astype(int)
    assert np.array_equal(allowed, mask[frames]) and np.array_equal(targets.argmax(1), frames % 6)
    model = build_model(8)
    set_weights(model, initial_weights(8, seed=0))
    config = TrainConfig(imitation_coef=1.0, max_grad_norm=None, action_filter=True,
                         imitation_replay=1)
    _, masked = compute_replay_gradients(model, features, targets, config, allowed=allowed)
    _, plain = compute_replay_gradients(model, features, targets, config)
    with torch.no_grad():
        logits = model(torch.from_numpy(features)).logits
    log_p = torch.log_softmax(logits.masked_fill(~torch.from_numpy(allowed), -1e9), 1)
    expected = float(-(torch.from_numpy(targets) * log_p).sum(1).mean())
    assert masked.imitation == pytest.approx(expected, rel=1e-5)
    assert masked.imitation < plain.imitation  # two choices left, not six


def test_the_masks_follow_their_frames_through_the_gate_and_the_ring():
    # Capacity 5, gated-out frames skipped, and a write that wraps: every stored frame's
    # mask is the one its segment had for it (frame f allows only actions f % 6 and 5).
    def masked(first: int, n: int, targets=None) -> Segment:
        seg = _segment(first, [(first + t) % 6 for t in range(n)], targets)
        mask = np.zeros((n, 6), bool)
        mask[np.arange(n), (first + np.arange(n)) % 6] = mask[:, 5] = True
        return dataclasses.replace(seg, allowed=mask)
    replay = DemonstrationReplay(5, PLANES, np.random.default_rng(0))
    gated = np.zeros((4, 6), np.float32)
    gated[[0, 2], [0, 2]] = 1.0  # frames 0 and 2 imitated, 1 and 3 gated out
    replay.add([masked(0, 4, gated), masked(10, 2)])
    replay.add([masked(20, 3)])  # wraps: 2 of the ring's slots at the end, 1 at the start
    assert _stored(replay) == [10, 11, 20, 21, 22]
    for f, allowed in zip(replay.features[:, 0, 0, 0].astype(int), replay.allowed):
        assert np.flatnonzero(allowed).tolist() == sorted({f % 6, 5}), f


def test_replayed_updates_teach_the_stored_choices():
    # The replayed gradient is the imitation term's: a few steps along it make the policy
    # choose the stored actions of random boards it could not tell apart before.
    rng = np.random.default_rng(2)
    features = rng.integers(0, 2, size=(64, *PLANES)).astype(np.float32)
    targets = np.zeros((64, 6), np.float32)
    targets[np.arange(64), rng.integers(0, 6, 64)] = 1.0
    model = build_model(8)
    set_weights(model, initial_weights(8, seed=0))
    config = TrainConfig(imitation_coef=1.0, max_grad_norm=None)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)

    def loss() -> float:
        with torch.no_grad():
            logits = model(torch.from_numpy(features)).logits
        return float(-(torch.from_numpy(targets) * torch.log_softmax(logits, 1)).sum(1).mean())

    before = loss()
    for _ in range(40):
        grads, stats = compute_replay_gradients(model, features, targets, config)
        assert stats.value == stats.policy == stats.entropy == 0.0 and stats.imitation > 0
        for name, p in model.named_parameters():
            p.grad = torch.as_tensor(np.array(grads[name]))
        optimizer.step()
    assert loss() < 0.5 * before


@pytest.mark.parametrize("action_filter", [False, True])
def test_a_demonstrator_pushes_its_replayed_updates_without_frames(tmp_path, action_filter):
    config = FAST.replace(envs_per_worker=2, imitation_replay=2, replay_capacity=100,
                          action_filter=action_filter)
    srv = ServerThread("tcp://127.0.0.1:*", tmp_path)
    try:
        worker = Worker(config, "demonstrator", "demo-replay", srv.endpoint, seed=3)
        summary = worker.run(max_updates=6, give_up_after_s=10)
        frames = srv.server.stats.snapshot(srv.server.version)["roles"]["demonstrator"]["frames"]
    finally:
        srv.stop()
    # Two played updates (2 games x 8 steps each), each followed by two replayed ones.
    assert (summary.updates, summary.replayed, summary.refused) == (6, 4, 0)
    assert summary.frames == frames == 2 * 2 * config.t_max
    assert worker.replay.added == summary.frames and worker.replay.size == summary.frames
    assert srv.server.version >= 6
    assert Worker(config, "a3c", "a", srv.endpoint, seed=3).replay is None


def test_the_loss_lines_keep_replayed_updates_apart(tmp_path, monkeypatch):
    # A line after every update (LOSS_LOG_S 0): a played update's line has no replayed part;
    # the next line holds the two replayed updates after it, apart from the next played one.
    import re

    import workers.worker as worker_module
    monkeypatch.setattr(worker_module, "LOSS_LOG_S", 0.0)
    config = FAST.replace(envs_per_worker=2, imitation_replay=2, replay_capacity=100)
    lines: list[str] = []
    srv = ServerThread("tcp://127.0.0.1:*", tmp_path)
    try:
        Worker(config, "demonstrator", "demo-lines", srv.endpoint, seed=3,
               log=lines.append).run(max_updates=3, give_up_after_s=10)
    finally:
        srv.stop()
    losses = [ln for ln in lines if "mean losses" in ln]
    assert len(losses) == 3, lines
    assert "replayed" not in losses[0] and losses[0].startswith("demo-lines: 1 updates")
    # The replayed ones: no played update among them (its terms are "-"), their imitated
    # share 1 (every replayed frame passed: there is no gate).
    replayed = [ln for ln in losses[1:] if "1 replayed updates" in ln]
    assert len(replayed) == 2, losses
    for ln in replayed:
        played, again = ln.split("; 1 replayed updates, mean losses: ")
        assert played.endswith("mean losses: " + " ".join(f"{name} -"
                                                          for name in UpdateStats._fields))
        assert re.search(r"imitation (\d+\.\d+)", again) and "imitated 1.0000" in again


def test_replay_settings_are_checked():
    with pytest.raises(ValueError, match="imitation_replay"):
        TrainConfig(imitation_replay=-1)
    with pytest.raises(ValueError, match="replay_capacity"):
        TrainConfig(replay_capacity=0)
    TrainConfig(imitation_replay=2, action_filter=True)  # each stored frame keeps its mask
    with pytest.raises(ValueError, match="imitation_replay needs imitation_coef > 0"):
        TrainConfig(imitation_replay=2, imitation_coef=0.0)
    with pytest.raises(ValueError, match="hot_rollouts >= 2"):
        TrainConfig(imitation_gate="halves", hot_rollouts=1)


def test_nothing_is_replayed_before_a_move_passed_the_gate_and_max_updates_holds(tmp_path):
    # A q-gap gate no search passes (its values lie in [-1, 1]): nothing is stored and
    # nothing replayed, and the demonstrator goes on (it used to sample an empty replay).
    never = FAST.replace(envs_per_worker=2, imitation_replay=3, imitation_gate="q-gap",
                         gate_threshold=5.0)
    srv = ServerThread("tcp://127.0.0.1:*", tmp_path)
    try:
        gated = Worker(never, "demonstrator", "demo-gated", srv.endpoint, seed=3)
        summary = gated.run(max_updates=2, give_up_after_s=10)
        assert (summary.updates, summary.replayed, gated.replay.size) == (2, 0, 0)
        # max_updates counts replayed updates too, and stops a round of them midway.
        config = FAST.replace(envs_per_worker=2, imitation_replay=3)
        summary = Worker(config, "demonstrator", "demo-cut", srv.endpoint, seed=3).run(
            max_updates=6, give_up_after_s=10)
        assert (summary.updates, summary.replayed) == (6, 4)  # played, 3 replayed, played, 1
    finally:
        srv.stop()
