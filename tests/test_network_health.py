"""A network that stops responding to the board (dead ReLUs) is seen and said, and the
orthogonal init that draws a network whose features keep their scale: real networks on the
states of real games."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from workers.config import TrainConfig
from workers.model import build_model, initial_weights, network_health
from experiments.network import game_states
from workers.worker import Worker

torch.set_num_threads(1)
NOWHERE = "tcp://127.0.0.1:9"  # nothing here talks to the server


def _states(count: int = 200, seed: int = 0) -> torch.Tensor:
    """Planes of ``count`` states of a random learner's games against Rule-based."""
    return game_states(count, "rule-based", "mini", seed, recent_cells=False)


def _kill(model) -> None:
    """Every dense unit's input below 0 for any state: the network's output is a constant."""
    with torch.no_grad():
        model.dense.bias.fill_(-1e4)


@pytest.mark.parametrize("init", ["default", "orthogonal"])
def test_a_fresh_network_responds_to_the_board(init):
    health = network_health(build_model(8, seed=1, init=init), _states())
    assert health.units == 128 and health.responsive > 32 and health.logit_spread > 0


def test_a_dead_network_is_seen_as_one():
    model = build_model(8, seed=1)
    _kill(model)
    assert network_health(model, _states()) == (0, 128, 0.0)


def test_the_orthogonal_init_keeps_the_features_scale_and_starts_near_uniform():
    x = _states()
    plain, ortho = build_model(8, seed=3), build_model(8, seed=3, init="orthogonal")
    with torch.no_grad():
        def features(m):
            return torch.relu(m.dense(m.conv(x.clone()).flatten(1)))
        assert features(ortho).std() > 3 * features(plain).std()
        probs = torch.softmax(ortho(x).logits, 1)
    assert torch.allclose(probs, torch.full_like(probs, 1 / 6), atol=0.05)
    for layer in [m for m in ortho.conv if isinstance(m, torch.nn.Conv2d)] + [ortho.dense]:
        w = layer.weight.flatten(1)
        assert torch.count_nonzero(layer.bias) == 0
        rows = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
        assert torch.allclose(rows, 2.0 * torch.eye(len(rows)), atol=1e-4)  # gain sqrt(2)
    same = initial_weights(8, seed=3, init="orthogonal")
    assert all(np.array_equal(v, ortho.state_dict()[k].numpy()) for k, v in same.items())
    with pytest.raises(ValueError, match="init must be one of default, orthogonal"):
        build_model(8, init="xavier")


def test_weight_init_is_a_named_choice_and_not_beside_init_from(tmp_path):
    with pytest.raises(ValueError, match="weight_init must be one of default, orthogonal"):
        TrainConfig(weight_init="xavier")
    ckpt = tmp_path / "ckpt.pt"
    ckpt.write_bytes(b"")
    with pytest.raises(ValueError, match="weight_init draws fresh weights; init_from loads"):
        TrainConfig(weight_init="orthogonal", init_from=str(ckpt))


def test_a_prelu_network_names_its_slopes_and_is_rebuilt_from_its_weights():
    from workers.model import model_for_weights

    x = _states()
    prelu = build_model(8, seed=2, activation="prelu", init="orthogonal")
    weights = initial_weights(8, seed=2, activation="prelu", init="orthogonal")
    slopes = [k for k in weights if k.endswith("weight") and weights[k].ndim == 1]
    assert slopes == ["conv.1.weight", "conv.3.weight", "conv.5.weight", "conv.7.weight",
                      "dense_act.weight"]
    assert all(np.all(weights[k] == np.float32(0.25)) for k in slopes)
    rebuilt = model_for_weights(weights)
    assert rebuilt.activation == "prelu"
    assert model_for_weights(initial_weights(8, seed=2)).activation == "relu"
    with torch.no_grad():
        assert torch.equal(rebuilt(x).logits, prelu(x).logits)
    with pytest.raises(ValueError, match="activation must be one of relu, prelu"):
        build_model(8, activation="tanh")
    with pytest.raises(ValueError, match="activation must be one of relu, prelu"):
        TrainConfig(activation="tanh")


@pytest.mark.parametrize("activation, passes", [("relu", False), ("prelu", True)])
def test_a_unit_off_for_every_state_passes_gradient_only_under_prelu(activation, passes):
    """What the PReLU variant is for: the dense bias pushed below every input (a dead
    network under ReLU) still leaves the convolutions a gradient, and the network's
    output still depends on the board."""
    x = _states()
    model = build_model(8, seed=1, activation=activation)
    _kill(model)
    out = model(x)
    (out.logits.std(0).sum() + out.value.sum()).backward()
    conv_grad = model.conv[0].weight.grad
    assert (conv_grad is not None and conv_grad.abs().sum() > 0) == passes
    assert (network_health(model, x).responsive > 0) == passes


def _worker(lines: list) -> Worker:
    """A real worker (no server) against Rule-based whose log lines go to ``lines``."""
    cfg = TrainConfig(opponent="rule-based", envs_per_worker=2, t_max=8)
    return Worker(cfg, "a3c", "a-health", NOWHERE, seed=1, log=lines.append)


def _loss_line(worker: Worker, stats, states=None) -> None:
    """Log a loss line now (one is due), after the update ``stats``, over ``states`` when
    given instead of the update's own."""
    if states is not None:
        worker._last_states = states
    worker._loss_since -= 3600
    worker._log_losses(stats, 16)


def test_a_worker_says_once_that_its_network_stopped_responding():
    lines = []
    worker = _worker(lines)
    try:
        _loss_line(worker, worker.play_and_learn()[2])
        assert "dense units respond" in lines[-1] and "WARNING" not in "".join(lines)
        _kill(worker.model)
        for _ in range(2):
            _loss_line(worker, worker.play_and_learn()[2])
        warnings = [line for line in lines if "WARNING" in line]
        assert len(warnings) == 1 and "none of its 128 dense units varies" in warnings[0]
        assert lines[-1].endswith("network: 0/128 dense units respond, logit spread 0")
    finally:
        worker.close()


@pytest.mark.parametrize("activation", ["relu", "prelu"])
def test_a_runs_server_starts_from_the_init_its_config_names(tmp_path, activation):
    from workers.launch.supervisor import make_server

    cfg = TrainConfig(weight_init="orthogonal", seed=5, bind="tcp://127.0.0.1:*",
                      activation=activation)
    server = make_server(cfg, str(tmp_path / "run"))
    try:
        expected = initial_weights(8, seed=5, init="orthogonal", activation=activation)
        assert set(server._views) == set(expected)
        assert all(np.array_equal(server._views[k], v) for k, v in expected.items())
    finally:
        server.close()


def test_analyze_network_tells_a_dead_run_from_a_live_one(tmp_path):
    from click.testing import CliRunner

    from cli import main
    from parameter_server.checkpoint import save_checkpoint

    for name, dead in (("live", False), ("dead", True)):
        weights = initial_weights(8, seed=0, planes=29)
        if dead:
            weights["dense.bias"][:] = -1e4
            weights["actor.bias"][:] = [0, 0, 9, 0, 0, 0]  # always Down, as a dead one did
        save_checkpoint(tmp_path / name / "checkpoints", 4, weights, {},
                        [(k, tuple(v.shape)) for k, v in weights.items()], {}, 0.0)
    result = CliRunner().invoke(main, ["analyze", "network", str(tmp_path / "live"),
                                       str(tmp_path / "dead"), "--states", "100"])
    assert result.exit_code == 0, result.output
    live, dead = result.output.strip().splitlines()
    assert "(version 4, 100 states): responds;" in live and "varying 0/128" not in live
    assert "DOES NOT RESPOND to the board" in dead and "varying 0/128; logit spread 0;" in dead
    assert dead.endswith("0.00 0.00 1.00 0.00 0.00 0.00")


def test_one_board_repeated_says_nothing_of_the_network():
    lines = []
    worker = _worker(lines)
    try:
        stats = worker.play_and_learn()[2]
        _loss_line(worker, stats, worker._last_states[:1].repeat(8, 1, 1, 1))  # a still game
        assert "mean losses" in lines[-1] and "network:" not in lines[-1]
        assert not any("WARNING" in line for line in lines)
    finally:
        worker.close()


def test_training_options_that_would_clash_are_refused_at_once():
    import click

    from cli import _config_options

    clashing = click.Command("x", params=[click.Option(["--lr"], type=float)])
    with pytest.raises(RuntimeError, match=r"share the options \['--lr'\]"):
        _config_options("train")(clashing)
