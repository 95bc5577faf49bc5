"""Episodes, segments and gradients of the workers, on the real game (no server needed)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from env.constants import LAY_BOMB, STOP
from workers.config import TrainConfig
from workers.model import build_model, get_weights, set_weights
from benchmarks.single_game import collect, network_chooser
from workers.rollout import Match
from workers.update import batch_loss, compute_batch_gradients


def _scripted(actions):
    """A chooser that plays ``actions`` then stops forever."""
    queue = list(actions)

    def choose(features, state, agent_id):
        return queue.pop(0) if queue else STOP
    return choose


def test_bomb_and_wait_is_a_suicide_at_step_ten():
    # A bomb laid in step 1 explodes during step 10 on the agent that stood still on it.
    match = Match("mini", "static", seed=3)
    seg = collect(match, _scripted([LAY_BOMB]), t_max=50)
    assert seg.done and len(seg) == 10
    assert seg.episodes == [{"reward": -1.0, "length": 10, "result": "loss",
                             "suicide": True, "frames": 10, "suicide_blast": True,
                             "lapse": 0.0}]
    assert seg.rewards.tolist() == [0.0] * 9 + [-1.0]
    assert seg.actions.tolist() == [LAY_BOMB] + [STOP] * 9
    assert seg.next_features is None
    assert match.state.step_count == 0  # the next episode has begun


def test_segments_cut_at_t_max_and_carry_the_bootstrap_state():
    match = Match("mini", "static", seed=1)
    seg1 = collect(match, _scripted([]), t_max=7)
    assert len(seg1) == 7 and not seg1.done and seg1.first_step == 0
    assert seg1.features.shape == (7, 28, 8, 8) and seg1.features.dtype == np.float32
    assert seg1.next_features.shape == (28, 8, 8)
    seg2 = collect(match, _scripted([]), t_max=7)
    assert seg2.first_step == 7
    np.testing.assert_array_equal(seg2.features[0], seg1.next_features)


def test_static_opponents_until_time_out_give_a_tie():
    # Both agents stand still for the whole game: a time-out, which OneVsOne scores -1 each.
    match = Match("mini", "static", seed=2)
    reports = []
    for _ in range(100):
        seg = collect(match, _scripted([]), t_max=200)
        reports += seg.episodes
        if reports:
            break
    assert reports == [{"reward": -1.0, "length": 800, "result": "tie", "suicide": False,
                        "suicide_blast": False, "lapse": 0.0,
                        "frames": 800}]


def _segment(seed=0, t_max=12):
    match = Match("mini", "static", seed=seed)
    model = build_model(8, seed=seed)
    return collect(match, network_chooser(model, np.random.default_rng(seed)), t_max)


def test_gradients_are_finite_and_name_every_parameter():
    model = build_model(8, seed=0)
    grads, stats = compute_batch_gradients(model, [_segment()], TrainConfig(), "a3c", 800.0)
    assert grads.keys() == dict(model.named_parameters()).keys()
    assert all(np.all(np.isfinite(g)) and g.dtype == np.float32 for g in grads.values())
    assert stats.imitation == 0.0 and stats.terminal == 0.0 and stats.grad_norm > 0


def test_demonstrator_adds_imitation_and_the_tp_head_adds_its_loss():
    seg = _segment()
    a3c_model = build_model(8, seed=0)
    demo_model = build_model(8, seed=0)
    g_a3c, s_a3c = compute_batch_gradients(a3c_model, [seg], TrainConfig(), "a3c", 800.0)
    g_demo, s_demo = compute_batch_gradients(demo_model, [seg], TrainConfig(), "demonstrator", 800.0)
    assert s_demo.imitation > 0
    assert s_demo.total == pytest.approx(s_a3c.total + s_demo.imitation, rel=1e-5)
    assert not np.allclose(g_a3c["actor.weight"], g_demo["actor.weight"])
    np.testing.assert_allclose(g_a3c["critic.weight"], g_demo["critic.weight"], rtol=1e-5,
                               atol=1e-8)
    tp = build_model(8, terminal_head=True, seed=0)
    _, s_tp = compute_batch_gradients(tp, [seg], TrainConfig(terminal_prediction=True), "a3c", 800.0)
    assert s_tp.terminal > 0


def test_bootstrap_uses_the_critic_unless_the_episode_ended():
    seg = _segment(t_max=5)
    assert not seg.done
    model = build_model(8, seed=0)
    with torch.no_grad():
        v_next = float(model(torch.from_numpy(seg.next_features)[None]).value[0])
        values = model(torch.from_numpy(seg.features)).value.numpy()
    cfg = TrainConfig(policy_coef=0.0, entropy_coef=0.0, value_coef=1.0)
    loss, _ = batch_loss(model, [seg], cfg, "a3c", 800.0)
    returns = v_next * cfg.gamma ** np.arange(5, 0, -1)  # all rewards are 0 mid-episode
    assert float(loss.detach()) == pytest.approx(np.mean((returns - values) ** 2), rel=1e-4)


def test_imitation_gradient_steps_teach_the_planner_action():
    # Plain SGD on the demonstrator loss of one segment makes the planner's action (here
    # always "up") more likely.
    seg = _segment(seed=4)
    seg.actions[:] = 1
    model = build_model(8, seed=4)
    cfg = TrainConfig()
    before = batch_loss(model, [seg], cfg, "demonstrator", 800.0)[1].imitation
    for _ in range(8):
        grads, _ = compute_batch_gradients(model, [seg], cfg, "demonstrator", 800.0)
        w = get_weights(model)
        set_weights(model, {k: w[k] - 0.2 * grads[k] for k in w})
    after = batch_loss(model, [seg], cfg, "demonstrator", 800.0)[1].imitation
    assert after < 0.5 * before


def test_flat_gradients_are_the_same_gradient_without_a_packing_copy():
    from parameter_server.protocol import Packed
    from workers.model import FlatGradients

    seg = _segment()
    named_model, flat_model = build_model(8, seed=0), build_model(8, seed=0)
    flat = FlatGradients(flat_model)
    for round_ in range(2):  # the second backward must overwrite, not add to, the first
        named, s_named = compute_batch_gradients(named_model, [seg], TrainConfig(), "demonstrator", 800.0)
        packed, s_flat = compute_batch_gradients(flat_model, [seg], TrainConfig(), "demonstrator", 800.0,
                                           flat)
        assert isinstance(packed, Packed) and flat.check(), "autograd kept the flat views"
        assert packed.vector.ctypes.data == flat.flat.data_ptr()  # the vector itself, no copy
        assert list(packed.layout.names) == list(named)
        for name, g in flat.named().items():
            np.testing.assert_allclose(g, named[name], rtol=1e-6, atol=1e-8)
        assert s_flat.grad_norm == pytest.approx(s_named.grad_norm, rel=1e-6)


def test_flat_gradients_gather_what_autograd_put_elsewhere():
    from workers.model import FlatGradients

    model = build_model(8, seed=1)
    flat = FlatGradients(model)
    first = next(model.parameters())
    first.grad = torch.ones_like(first)  # as if something replaced the view
    assert not flat.check()
    flat.gather()
    assert flat.check() and float(flat.flat[:first.numel()].sum()) == first.numel()
