"""The training config (defaults, TOML files, command-line precedence) and the ``eval`` and
``--help`` of the CLI commands."""
from __future__ import annotations

import json
import os
import re
from dataclasses import fields

import click
import pytest
from click.testing import CliRunner

from cli import main
from parameter_server.checkpoint import save_checkpoint
from workers.config import (SERVER_AND_RUN_FIELDS, TrainConfig, build_config, field_docs,
                            parse_duration, read_config_file)
from workers.model import initial_weights


def _options(command: str) -> dict[str, click.Option]:
    return {p.name: p for p in main.commands[command].params if isinstance(p, click.Option)}


def test_train_options_are_generated_from_the_config_fields():
    # One source: every TrainConfig field is a train option with the field's default and
    # docstring; a field added to the dataclass appears on the command line by itself.
    options = _options("train")
    docs = field_docs()
    for f in fields(TrainConfig):
        assert f.name in options, f.name
        assert options[f.name].default == f.default, f.name
        assert options[f.name].help == docs[f.name] and docs[f.name], f.name
    worker = _options("worker")
    assert "t_max" in worker and "timeout_s" in worker
    assert not set(worker) & set(SERVER_AND_RUN_FIELDS)


def test_generated_options_parse_types_durations_and_none():
    seen = {}

    def fake_train(config, echo):
        seen["config"] = config
        raise RuntimeError("stop here")

    import workers.launch.supervisor as supervisor
    original = supervisor.train
    supervisor.train = fake_train
    try:
        result = CliRunner().invoke(main, [
            "train", "--t-max", "7", "--timeout", "2m", "--duration", "90s",
            "--max-grad-norm", "none", "--no-terminal-prediction", "--rollout-policy",
            "rule-based", "--max-staleness", "3"])
    finally:
        supervisor.train = original
    assert result.exit_code == 1 and "stop here" in result.output
    c = seen["config"]
    assert (c.t_max, c.timeout_s, c.duration_s, c.max_grad_norm, c.rollout_policy,
            c.max_staleness) == (7, 120.0, 90.0, None, "rule-based", 3)
    bad = CliRunner().invoke(main, ["train", "--timeout", "soon"])
    assert bad.exit_code == 2 and "not a duration" in bad.output


@pytest.mark.parametrize("changes, message", [
    ({"opponent": "foo"}, "opponent: unknown agent 'foo'"),
    ({"opponent": "mcts:zz"}, "bad mcts agent spec"),
    ({"game": "nope"}, "unknown game config 'nope'"),
    ({"bind": "garbage"}, "not an endpoint"),
    ({"bind": "tcp://127.0.0.1:99999"}, "port 99999 is not in 1-65535"),
    ({"bind": "tcp://127.0.0.1:6000", "stats_bind": "tcp://*:6000"}, "own port"),
    ({"planner": "tcp://127.0.0.1:*"}, "can only be bound"),
    ({"lr": float("nan")}, "lr must be a finite number"),
    ({"workers": -1}, "workers must be >= 0"),
    ({"seed": -5}, "seed must be >= 0"),
    ({"resume": "/nonexistent/ckpt.pt"}, "does not exist"),
    ({"init_from": "/nonexistent/run"}, "init_from: /nonexistent/run does not exist"),
])
def test_the_whole_config_is_checked_when_it_is_built(changes, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        TrainConfig(**changes)


@pytest.mark.parametrize("args, message", [
    (["--opponent", "foo"], "opponent: unknown agent 'foo'"),
    (["--game", "nope"], "unknown game config 'nope'"),
    (["--workers", "0", "--demonstrators", "0"], "needs at least one worker"),
    (["--bind", "tcp://127.0.0.1:99999"], "port 99999"),
])
def test_train_refuses_a_bad_config_before_any_process_starts(tmp_path, args, message):
    run_dir = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", "--run-dir", str(run_dir), *args])
    assert result.exit_code == 1, result.output
    assert message in result.output and "Traceback" not in result.output
    assert not run_dir.exists()  # nothing was started, not even the run directory
    # The same names in a TOML file are refused the same way.
    if args[0] == "--opponent":
        path = tmp_path / "run.toml"
        path.write_text('opponent = "foo"\n')
        result = CliRunner().invoke(main, ["train", "--config", str(path)])
        assert result.exit_code == 1 and message in result.output


def test_paper_defaults():
    c = TrainConfig()
    assert (c.gamma, c.value_coef, c.policy_coef, c.entropy_coef, c.imitation_coef) == (
        0.999, 0.5, 1.0, 0.01, 1.0)
    assert (c.lr, c.adam_eps, c.weight_decay) == (1e-4, 1e-5, 1e-5)
    assert (c.game, c.opponent, c.rollouts, c.terminal_prediction) == ("mini", "static", 75,
                                                                      False)


@pytest.mark.parametrize("text, seconds", [("90", 90.0), ("60s", 60.0), ("30m", 1800.0),
                                           ("1.5h", 5400.0), ("500ms", 0.5), (7, 7.0)])
def test_parse_duration(text, seconds):
    assert parse_duration(text) == seconds


@pytest.mark.parametrize("bad", ["", "ten", "5d", "0s", -3])
def test_parse_duration_refuses(bad):
    with pytest.raises(ValueError):
        parse_duration(bad)


def test_file_then_command_line(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('[train]\nt_max = 5\nopponent = "rule-based"\nduration = "2m"\n'
                    'workers = 3\n')
    cfg = build_config(read_config_file(path), {"workers": 4})
    assert (cfg.t_max, cfg.opponent, cfg.duration_s, cfg.workers) == (5, "rule-based", 120.0, 4)
    flat = tmp_path / "flat.toml"
    flat.write_text("gamma = 0.99\n")
    assert build_config(read_config_file(flat)).gamma == 0.99


def test_config_refuses_unknown_names_wrong_types_and_bad_values(tmp_path):
    with pytest.raises(ValueError, match="unknown training option 'tmax'"):
        build_config({"tmax": 5})
    with pytest.raises(ValueError, match="integer"):
        build_config({"t_max": "5"})
    with pytest.raises(ValueError, match="positive"):
        build_config({"t_max": 0})
    with pytest.raises(ValueError, match="in-process"):
        build_config({"rollout_policy": "policy", "planner": "tcp://127.0.0.1:5"})
    bad = tmp_path / "x.ini"
    bad.write_text("")
    with pytest.raises(ValueError, match="toml"):
        read_config_file(bad)


def test_train_command_reads_a_config_file_under_its_options(tmp_path):
    # An invalid value in the file is reported as a click error, before anything starts.
    path = tmp_path / "bad.toml"
    path.write_text("t_max = -1\n")
    result = CliRunner().invoke(main, ["train", "--config", str(path)])
    assert result.exit_code != 0 and "t_max must be positive" in result.output


@pytest.mark.parametrize("command", ["worker", "train", "eval"])
def test_help(command):
    result = CliRunner().invoke(main, [command, "--help"])
    assert result.exit_code == 0 and "Options:" in result.output


def _bomb_checkpoint(tmp_path):
    """A network that always lays a bomb (and then stands on it): greedy and sampled alike
    commit suicide at step 10 against the static opponent."""
    weights = initial_weights(8, seed=0)
    weights["actor.weight"][:] = 0.0
    weights["actor.bias"][:] = [0, 0, 0, 0, 0, 50]
    layout = [(k, tuple(v.shape)) for k, v in weights.items()]
    return save_checkpoint(tmp_path / "checkpoints", 7, weights, {}, layout, {}, 0.0)


def test_eval_command_on_a_known_policy(tmp_path):
    _bomb_checkpoint(tmp_path)
    # --no-progress: on a loaded machine the 10 s progress line (stderr, which the runner
    # mixes into the output) would land in the JSON.
    result = CliRunner().invoke(main, ["eval", "--checkpoint", str(tmp_path), "--games", "3",
                                       "--json", "--no-progress"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["version"] == 7
    for r in report["results"]:
        assert (r["games"], r["losses"], r["suicides"], r["mean_length"]) == (3, 3, 3, 10.0)
        assert r["suicide_rate"] == 1.0 and r["win_rate"] == 0.0
    table = CliRunner().invoke(main, ["eval", "--checkpoint", str(tmp_path), "--games", "1"])
    assert "greedy" in table.output and "sampled" in table.output


def test_eval_refuses_a_board_the_network_does_not_fit(tmp_path):
    _bomb_checkpoint(tmp_path)
    result = CliRunner().invoke(main, ["eval", "--checkpoint", str(tmp_path), "--game", "ffa",
                                       "--games", "1"])
    assert result.exit_code != 0 and "8x8" in result.output


def test_progress_line_shows_the_a3c_role_first_and_survives_an_empty_snapshot():
    from workers.launch.supervisor import progress_line

    snap = {"version": 12, "updates_per_s": 3.5, "frames": 900, "frames_per_s": 40.0,
            "roles": {"a3c": {"episodes": 8, "win_rate": 0.25, "suicide_rate": 0.5,
                              "recent": {"episodes": 8, "win_rate": 0.25, "suicide_rate": 0.5}},
                      "demonstrator": {"accepted": 4, "frames": 80, "episodes": 1}}}
    line = progress_line(snap, 30.0)
    assert "v12" in line and "a3c episodes     8 win  25% suicide  50%" in line
    assert "demo updates 4 frames 80 episodes 1" in line
    assert "win    -" in progress_line({}, 0.0)


def test_yaml_config_file_or_a_clear_refusal(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("train:\n  t_max: 7\n")
    try:
        import yaml  # noqa: F401
    except ImportError:
        with pytest.raises(ValueError, match="PyYAML"):
            read_config_file(path)
        return
    assert build_config(read_config_file(path)).t_max == 7


def test_init_from_names_each_seeds_own_run(tmp_path):
    # An experiment's seeds each go on from their own earlier run: {seed} is the run's seed,
    # and such a path is checked when the run starts, not when the spec is read.
    from workers.config import init_path

    from workers.config import with_start_paths
    from workers.launch.supervisor import Supervisor

    cfg = TrainConfig(init_from=str(tmp_path / "static" / "seed-{seed}"), seed=3)
    assert init_path(cfg) == tmp_path / "static" / "seed-3"
    assert init_path(TrainConfig()) is None
    assert "init_from" in SERVER_AND_RUN_FIELDS  # a server field: pi-a3c worker has no such option
    # A launcher refuses a seed whose run is missing before it starts anything ...
    with pytest.raises(ValueError, match="seed-3 does not exist .the run's seed is 3"):
        Supervisor(cfg.replace(run_dir=str(tmp_path / "run")))
    assert not (tmp_path / "run").exists()
    (tmp_path / "static" / "seed-3").mkdir(parents=True)
    assert with_start_paths(cfg).init_from == cfg.init_from
    # ... makes a relative path absolute (a Ray server actor has another working directory)
    # ... and does not ask for it once the run resumes from its own checkpoints.
    rel = TrainConfig(init_from="runs/x/seed-{seed}", resume=str(tmp_path))
    assert with_start_paths(rel).init_from == os.path.abspath("runs/x/seed-{seed}")
    assert TrainConfig(init_from="/gone/run", resume=str(tmp_path)).init_from == "/gone/run"
