"""``pi-a3c analyze policy``: a trained policy's action shares and its one-action games,
on real games with networks whose actor head is known."""
from __future__ import annotations

import numpy as np
from click.testing import CliRunner

from cli import main
from experiments.policy_actions import policy_actions
from tests.test_policy_agent import _checkpoint


def test_a_policy_that_ignores_the_board_plays_every_game_with_one_action(tmp_path):
    _checkpoint(tmp_path, np.array([0, 0, 0, 9, 0, 0], np.float32))  # Left, whatever it sees
    result = policy_actions(f"policy:{tmp_path}:greedy", "static", games=3, seed=1)
    assert result.counts[3] == result.moves > 0
    assert result.one_action_games == 3 and result.ties == 3  # it walks into a wall
    assert result.shares[3] == 1.0


def test_a_sampled_uniform_policy_spreads_its_moves_and_the_cli_says_so(tmp_path):
    _checkpoint(tmp_path, np.zeros(6, np.float32))
    result = policy_actions(f"policy:{tmp_path}:sample", "static", games=3, seed=1)
    assert result.one_action_games == 0
    assert all(share > 0 for share in result.shares) and result.wins + result.ties + \
        result.losses == 3
    out = CliRunner().invoke(main, ["analyze", "policy", str(tmp_path), "--mode", "sample",
                                    "--games", "2"])
    assert out.exit_code == 0, out.output
    assert "action shares: stop " in out.output and "of 2" in out.output
    missing = CliRunner().invoke(main, ["analyze", "policy", str(tmp_path / "nope")])
    assert missing.exit_code != 0
