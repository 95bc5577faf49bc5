"""The paper's network: shapes, parameter count, and the weight/gradient conversions."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from workers.model import (NUM_PLANES, WeightsMismatch, build_model, get_gradients,
                           get_weights, initial_weights, parameter_count, set_weights)


def test_parameter_count_matches_the_paper_layout():
    # conv 28->32: 8,096; three conv 32->32: 3 x 9,248; dense 2048->128: 262,272;
    # actor 774; critic 129.
    assert parameter_count(build_model(8)) == 8096 + 3 * 9248 + 262272 + 774 + 129 == 299015
    # The A3C-TP head adds one linear unit on the 128 hidden units.
    assert parameter_count(build_model(8, terminal_head=True)) == 299015 + 129


def test_output_shapes():
    model = build_model(8, terminal_head=True)
    out = model(torch.zeros(5, NUM_PLANES, 8, 8))
    assert out.logits.shape == (5, 6)
    assert out.value.shape == (5,)
    assert out.terminal.shape == (5,)
    assert torch.all((out.terminal > 0) & (out.terminal < 1))
    assert build_model(11)(torch.zeros(2, NUM_PLANES, 11, 11)).terminal is None


def test_seeded_models_agree_and_weights_round_trip():
    a, b = initial_weights(8, seed=3), initial_weights(8, seed=3)
    assert a.keys() == b.keys()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert all(v.dtype == np.float32 for v in a.values())
    other = build_model(8, seed=4)
    set_weights(other, a)
    assert all(np.array_equal(get_weights(other)[k], a[k]) for k in a)


def test_set_weights_refuses_wrong_names_shapes_and_nan():
    model = build_model(8)
    weights = get_weights(model)
    with pytest.raises(WeightsMismatch, match="missing"):
        set_weights(model, {k: v for k, v in weights.items() if k != "actor.bias"})
    with pytest.raises(WeightsMismatch, match="shape"):
        set_weights(model, initial_weights(11))
    bad = dict(weights)
    bad["critic.bias"] = np.array([np.nan], np.float32)
    with pytest.raises(WeightsMismatch, match="NaN"):
        set_weights(model, bad)


def test_gradients_cover_every_parameter():
    model = build_model(8, terminal_head=True)
    out = model(torch.rand(2, NUM_PLANES, 8, 8))
    out.value.sum().backward()  # the actor and TP heads take no part
    grads = get_gradients(model)
    assert grads.keys() == dict(model.named_parameters()).keys()
    assert not np.any(grads["actor.weight"])
    assert np.any(grads["critic.weight"])
