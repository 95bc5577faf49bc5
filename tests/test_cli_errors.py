"""Bad input to the game and evaluation commands gives one clear line and a non-zero exit,
before any work is done and without leaving a half-written file behind: output paths, bad
checkpoint files, counts, agent indices."""
from __future__ import annotations

import time
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from cli import main


def _refused(result, code: int, *needles: str) -> None:
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in result.output, result.output


def test_record_checks_its_output_path_before_playing(tmp_path):
    # It used to play the whole game, then end in a FileNotFoundError traceback.
    run = CliRunner().invoke
    start = time.monotonic()
    _refused(run(main, ["record", "--agents", "static,static", "--out",
                        "/nonexistent/dir/g.json"]), 1,
             "cannot write the replay /nonexistent/dir/g.json: directory /nonexistent/dir "
             "does not exist")
    assert time.monotonic() - start < 5  # a static game runs its 800 steps otherwise
    _refused(run(main, ["record", "--out", str(tmp_path)]), 2, "is a directory")
    ok = run(main, ["record", "--max-steps", "5", "--out", str(tmp_path / "g.json")])
    assert ok.exit_code == 0 and (tmp_path / "g.json").is_file()


@pytest.fixture
def team_replay(tmp_path):
    path = tmp_path / "team.json"
    result = CliRunner().invoke(main, ["record", "--config", "team", "--agents",
                                       "random,random,random,random", "--max-steps", "5",
                                       "--out", str(path)])
    assert result.exit_code == 0, result.output
    return path


def test_replay_refuses_an_agent_the_game_does_not_have_and_writes_nothing(tmp_path,
                                                                           team_replay):
    run = CliRunner().invoke
    mini = tmp_path / "mini.json"
    assert run(main, ["record", "--max-steps", "5", "--out", str(mini)]).exit_code == 0
    # On a 2-agent game --view-of 5 was silently the full view.
    _refused(run(main, ["replay", str(mini), "--view-of", "5", "--gif", str(tmp_path / "m.gif")]),
             2, "5 is not an agent of this mini game (agents 0..1)")
    # On a team game the error left an empty GIF behind.
    gif = tmp_path / "t.gif"
    _refused(run(main, ["replay", str(team_replay), "--view-of", "4", "--gif", str(gif)]), 2,
             "agents 0..3")
    assert not gif.exists()
    _refused(run(main, ["replay", str(team_replay), "--gif", "/nonexistent/t.gif"]), 1,
             "does not exist")
    _refused(run(main, ["replay", str(team_replay), "--png-dir", str(team_replay)]), 2,
             "is a file")
    ok = run(main, ["replay", str(team_replay), "--view-of", "3", "--gif", str(gif)])
    assert ok.exit_code == 0 and gif.stat().st_size > 0


class NotData:
    """An object a weights-only load refuses (a pickle of it would run code to rebuild)."""


@pytest.mark.parametrize("content, says", [
    (b"\x8f\x13 random bytes \x00\xff" * 100, "not a PyTorch archive"),
    (b"hello world\n", "not a PyTorch archive"),
    (b"", "not a PyTorch archive"),
    ("pickle", "not a PyTorch file of tensors and plain data"),
    ("tensors", "without this project's format tag"),
])
def test_a_file_that_is_not_a_checkpoint_is_named_so(tmp_path, content, says):
    # Random bytes gave torch's advice to retry with weights_only=False (which would run
    # arbitrary code); a text file gave "...checkpoint: 101".
    path = tmp_path / "ckpt.pt"
    if content == "pickle":
        torch.save({"x": NotData()}, path)
    elif content == "tensors":
        torch.save({"w": torch.zeros(2)}, path)
    else:
        path.write_bytes(content)
    result = CliRunner().invoke(main, ["eval", "--checkpoint", str(path), "--games", "1"])
    _refused(result, 1, f"{path} is not a pi-a3c", says)
    assert "weights_only" not in result.output


@pytest.mark.parametrize("args, needle", [
    (["eval", "--checkpoint", ".", "--games", "0"], "--games"),
    (["eval", "--checkpoint", ".", "--games", "-2"], "--games"),
    (["play", "--games", "0"], "--games"),
    (["play", "--procs", "0"], "--procs"),
    (["analyze", "suicide", "--config", "mini", "--boards", "0"], "--boards"),
])
def test_counts_below_one_are_refused(args, needle):
    # eval --games 0 printed "-0.0%" and nan; play --games 0 printed "decisions/s inf".
    _refused(CliRunner().invoke(main, args), 2, needle)


@pytest.mark.parametrize("spec, needle", [
    ("nobody", "unknown agent 'nobody'"),
    ("mcts:x", "bad mcts agent spec"),
    ("policy:/no/such/run", "names no existing run"),
])
def test_analyze_planner_refuses_a_demonstrator_that_cannot_be_built(spec, needle):
    # The same check as train's --demonstrator-agent and --opponent (one helper), before
    # any game is recorded.
    start = time.monotonic()
    result = CliRunner().invoke(main, ["analyze", "planner", "--demonstrator", spec])
    _refused(result, 2, "--demonstrator", needle)
    assert time.monotonic() - start < 30


@pytest.mark.parametrize("args,option", [
    (["play", "--seed", "-1"], "'--seed'"),
    (["record", "--seed", "-1", "--out", "x.json"], "'--seed'"),
    (["eval", "--checkpoint", ".", "--seed", "-1"], "'--seed'"),
    (["analyze", "suicide", "--config", "mini", "--seed", "-1"], "'--seed'"),
    (["analyze", "planner", "--seed", "-1"], "'--seed'"),
    (["experiment", str(Path(__file__).resolve().parents[1] / "experiments" /
                        "sb3-vs-a3c-static.toml"), "--seeds", "1,-1", "--dry-run"], "'--seeds'"),
])
def test_a_negative_seed_is_refused_naming_its_option(args, option):
    # It used to end in "expected non-negative integer" (numpy's words) or a traceback.
    _refused(CliRunner().invoke(main, args), 2, option)
