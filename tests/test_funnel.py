"""The demonstrator funnel (`pi-a3c analyze planner --variant ...`): real games, real
searches, one row per variant."""
from __future__ import annotations

import dataclasses
import json
import math

from click.testing import CliRunner

from cli import main
from experiments.funnel import format_funnel, run_funnel


def test_every_variant_gets_a_row_measured_the_same_way():
    rows, table = run_funnel(["mcts:10:d4", "mcts:10:d4:random-ties", "rule-based"],
                             games=3, record_games=3, replans=2, steps=20, seed=1)
    assert [r.variant for r in rows] == ["mcts:10:d4", "mcts:10:d4:random-ties", "rule-based"]
    for r in rows:
        assert sum(r.static) == 3 and sum(r.rule_based) == 3
        assert r.decisions > 0 and 0 <= r.bomb_share <= 1 and 0 <= r.quiet_share <= 1
        assert math.isfinite(r.held_out_loss) and r.marginal_entropy <= math.log(6) + 1e-9
        # The best point of the check is one of its points, the end among them.
        assert r.held_out_best <= r.held_out_loss
    search, ties, agent = rows
    for r in (search, ties):
        assert r.ms_per_move > 0 and 0 <= r.agreement_quiet <= 1
        assert 0 <= r.margin_pass <= 1 and 0 <= r.q_gap_pass <= 1
    # An agent has no search: no time per move, no replans, no gates.
    assert math.isnan(agent.ms_per_move) and math.isnan(agent.agreement_quiet)
    assert math.isnan(agent.margin_pass)
    lines = table.splitlines()
    assert lines[0].startswith("variant") and sum(ln.startswith("mcts:10:d4") for ln in lines) == 2
    assert format_funnel(rows, 3) == table
    # A spec longer than the column is printed whole, and the columns stay aligned.
    long_name = "mcts:75:safe:progress0.5:c0.3:random-ties"
    longer = format_funnel([dataclasses.replace(search, variant=long_name), agent], 3)
    first, second = longer.splitlines()[2:4]
    assert first.startswith(long_name + " ")
    assert second[:len(long_name) + 1] == "rule-based".ljust(len(long_name) + 1)


def test_the_cli_prints_the_funnel_as_json_too():
    out = CliRunner().invoke(main, ["analyze", "planner", "--variant", "mcts:6:d2",
                                    "--games", "2", "--match-games", "1", "--replans", "1",
                                    "--steps", "5", "--json"])
    assert out.exit_code == 0, out.output
    rows = json.loads(out.output[out.output.index("["):])
    assert rows[0]["variant"] == "mcts:6:d2" and sum(rows[0]["static"]) == 1
    bad = CliRunner().invoke(main, ["analyze", "planner", "--variant", "mcts:bogus"])
    assert bad.exit_code != 0 and "--variant" in bad.output
