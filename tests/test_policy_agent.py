"""A trained network as a player: ``policy:RUN_DIR_OR_CHECKPOINT[:greedy|sample]`` in play,
record, eval (as the opponent) and as the training opponent."""
from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

import workers  # noqa: F401  (registers policy)
from cli import main
from env import get_config, new_game
from env.agents import make_agent
from env.observe import observe
from env.replays.replay import load, record_game
from parameter_server.checkpoint import save_checkpoint
from workers.model import initial_weights
from workers.policy_agent import PolicyAgent, parse_argument


def _checkpoint(directory, bias, version=7, board=8):
    """A network whose actor head ignores its input: the action probabilities are
    softmax(bias)."""
    weights = initial_weights(board, seed=0)
    weights["actor.weight"][:] = 0.0
    weights["actor.bias"][:] = bias
    layout = [(k, tuple(v.shape)) for k, v in weights.items()]
    return save_checkpoint(directory / "checkpoints", version, weights, {}, layout, {}, 0.0)


def test_argument_parsing():
    assert parse_argument("runs/x") == ("runs/x", "greedy")
    assert parse_argument("runs/x:sample") == ("runs/x", "sample")
    assert parse_argument("runs/x:greedy") == ("runs/x", "greedy")
    assert parse_argument("/a:b/c.pt") == ("/a:b/c.pt", "greedy")
    with pytest.raises(ValueError, match="needs a checkpoint"):
        make_agent("policy", seed=0)


def test_a_bombing_policy_plays_and_kills_itself(tmp_path):
    _checkpoint(tmp_path, [0, 0, 0, 0, 0, 50])
    result = CliRunner().invoke(main, ["play", "--agents", f"policy:{tmp_path},static",
                                       "--games", "3", "--json", "--no-progress"])
    assert result.exit_code == 0, result.output
    slot0 = json.loads(result.output)["slots"][0]
    assert (slot0["losses"], slot0["suicides"]) == (3, 3)
    assert json.loads(result.output)["mean_episode_length"] == 10.0


def test_greedy_and_sampled_modes(tmp_path):
    # Probabilities 0.5 Up, 0.5 Down (and ~0 for the rest): greedy always takes Up (the
    # first of the tied), sample draws both, reproducibly for a seed.
    ckpt = _checkpoint(tmp_path, [-50, 0, 0, -50, -50, -50])
    out = tmp_path / "g.json"
    result = CliRunner().invoke(main, ["record", "--agents", f"policy:{ckpt}:greedy,static",
                                       "--max-steps", "30", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert {a[0] for a in load(out).actions} == {1}
    moves = []
    for seed in (1, 1, 2):
        agent = make_agent(f"policy:{tmp_path}:sample", seed=seed)
        assert isinstance(agent, PolicyAgent) and agent.version == 7
        rec = record_game("mini", [agent, "static"], seed=0, max_steps=40)
        moves.append([a[0] for a in rec.actions])
    assert set(moves[0]) == {1, 2} and moves[0] == moves[1] and moves[0] != moves[2]


def test_probabilities_follow_the_network(tmp_path):
    _checkpoint(tmp_path, [0, 1, 2, 3, 4, 5])
    agent = make_agent(f"policy:{tmp_path}", seed=0)
    agent.init_agent(0, get_config("mini"))
    agent.reset()
    p = agent.probabilities(observe(new_game("mini", 0), 0))
    want = np.exp(np.arange(6.0)) / np.exp(np.arange(6.0)).sum()
    assert np.allclose(p, want)


def test_eval_against_a_frozen_policy_opponent(tmp_path):
    learner = tmp_path / "learner"
    frozen = tmp_path / "frozen"
    _checkpoint(learner, [50, 0, 0, 0, 0, 0])   # always Stop
    _checkpoint(frozen, [0, 0, 0, 0, 0, 50])    # always Bomb: dies at step 10
    result = CliRunner().invoke(main, ["eval", "--checkpoint", str(learner), "--opponent",
                                       f"policy:{frozen}", "--games", "2", "--json",
                                       "--no-progress"])
    assert result.exit_code == 0, result.output
    for r in json.loads(result.output)["results"]:
        assert (r["wins"], r["mean_length"]) == (2, 10.0)


def test_a_policy_as_the_training_opponent(tmp_path):
    from workers.rollout import Match

    _checkpoint(tmp_path, [0, 0, 0, 0, 0, 50])
    match = Match("mini", f"policy:{tmp_path}", seed=3)
    report = None
    for _ in range(20):
        _, report = match.advance(0)
        if report:
            break
    assert report is not None and report["result"] == "win" and report["length"] == 10


def test_a_board_the_network_does_not_fit_is_refused(tmp_path):
    _checkpoint(tmp_path, [0] * 6)
    result = CliRunner().invoke(main, ["play", "--config", "ffa", "--agents",
                                       f"policy:{tmp_path},static,static,static",
                                       "--games", "1"])
    assert result.exit_code != 0 and "8x8" in result.output
    missing = CliRunner().invoke(main, ["play", "--agents", f"policy:{tmp_path}/nope,static"])
    assert missing.exit_code != 0 and "no checkpoint" in missing.output


def test_eval_plays_stratified_layouts_and_a_29_plane_checkpoint(tmp_path):
    # A checkpoint of a recent-cells run (29 input planes) evaluates as any other, and
    # --layouts stratified gives every start layout its share of the games.
    weights = initial_weights(8, seed=0, planes=29)
    weights["actor.weight"][:] = 0.0
    weights["actor.bias"][:] = [50, 0, 0, 0, 0, 0]  # always Stop: every game a tie
    layout = [(k, tuple(v.shape)) for k, v in weights.items()]
    save_checkpoint(tmp_path / "checkpoints", 3, weights, {}, layout, {}, 0.0)
    result = CliRunner().invoke(main, ["eval", "--checkpoint", str(tmp_path), "--games", "6",
                                       "--layouts", "stratified", "--json", "--no-progress"])
    assert result.exit_code == 0, result.output
    for r in json.loads(result.output)["results"]:
        assert r["ties"] == 6
        assert [r[f"games_{name}"] for name in ("adjacent", "anti-diagonal", "main-diagonal")] \
            == [2, 2, 2]
    # A game that starts in one layout cannot be stratified: refused, not played as natural.
    refused = CliRunner().invoke(main, ["eval", "--checkpoint", str(tmp_path), "--games", "2",
                                        "--game", "OneVsOne-v0", "--layouts", "stratified",
                                        "--no-progress"])
    assert refused.exit_code != 0 and "draws its start corners" in refused.output
