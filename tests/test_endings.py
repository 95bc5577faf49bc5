"""How games end (`env.endings`): drawn boards whose deaths are known, replayed; and the
`pi-a3c analyze endings` command on real games."""
from __future__ import annotations

from click.testing import CliRunner

from env.constants import STOP
from env.endings import BOTH, OTHER, OWN, UNKNOWN, cause_of, deaths_of, endings_report, \
    nearest_other, outcome_of
from env.replays.replay import from_actions

from boards import bomb, flame, make_state


def test_a_death_says_whose_bomb_and_how_close_the_other_agent_stood():
    # Agent 1, boxed in beside its own bomb, with agent 0 on the only cell it could have
    # left by: its own bomb kills it with the other agent 1 cell away; agent 0, out of
    # the blast's reach (strength 1), wins.
    s = make_state("""
        # # # # # # # #
        # 1 0 . . . . #
        # # # # # # . #
        # . . . . . . #
        # . . . . . . #
        # . . . . . . #
        # . . . . . . #
        # # # # # # # #
    """, config="mini", bombs=[bomb(1, 1, life=3, strength=1, owner=1)])
    rep = from_actions(s, [(STOP, STOP)] * 3)
    assert rep.result["result"] == "Win" and rep.result["winners"] == [0]
    (death,) = deaths_of(rep, game=7, window=6)
    assert (death.game, death.slot, death.step, death.cause) == (7, 1, 3, OWN)
    assert death.nearest == (1, 1, 1) and death.closest == 1  # the 3 states before: 0, 1, 2
    assert outcome_of(rep, 0) == "win" and outcome_of(rep, 1) == "loss"
    assert deaths_of(rep, window=1)[0].nearest == (1,)


def test_a_death_by_the_others_bomb_far_from_it():
    # Agent 0 laid a bomb long ago and walked off; agent 1 stands in its blast.
    s = make_state("""
        # # # # # # # #
        # 1 b . . . # #
        # # # # # . # #
        # # # # # . . #
        # # # # # # . #
        # # # # # # 0 #
        # # # # # # # #
        # # # # # # # #
    """, config="mini", bombs=[bomb(1, 2, life=2, strength=2, owner=0)])
    rep = from_actions(s, [(STOP, STOP)] * 2)
    (death,) = deaths_of(rep)
    assert death.slot == 1 and death.cause == OTHER and death.nearest == (9, 9)
    report = endings_report(["a", "b"], [{"win": 1, "tie": 0, "loss": 0},
                                         {"win": 0, "tie": 0, "loss": 1}], [death], 1, 6)
    assert "seat 0 (a): win 1 / tie 0 / loss 0 of 1\n  no deaths" in report
    assert ("died by another's bomb: 1; the nearest other agent within 2 cells in the last 6 "
            "steps in 0 (0%); closest distance: 9: 1") in report


def test_causes_and_distances_with_no_one_else_alive():
    assert cause_of(0, [0]) == OWN and cause_of(0, [1]) == OTHER and cause_of(0, [0, 1]) == BOTH
    assert cause_of(2, [0, 0, 2]) == BOTH and cause_of(1, []) == UNKNOWN
    s = make_state("""
        # # # # # # # #
        # 0 . . . . . #
        # . . . . . . #
        # . . . . . . #
        # . . . . . . #
        # . . . . . . #
        # . . . . . . #
        # # # # # # # #
    """, config="mini", dead={1: (6, 6)})
    assert nearest_other(s, 0) is None
    game_without_deaths = from_actions(s, [(STOP, STOP)])
    assert deaths_of(game_without_deaths) == []


def test_analyze_endings_plays_the_match_and_prints_each_seat():
    from cli import main

    out = CliRunner().invoke(main, ["analyze", "endings", "--agents", "random,static",
                                    "--games", "4", "--no-progress"])
    assert out.exit_code == 0, out.output
    lines = out.output.splitlines()
    assert lines[0] == "mini: random vs static, 4 games from seed 0"
    assert lines[1].startswith("seat 0 (random): win ") and lines[1].endswith(" of 4")
    assert any(ln.startswith("seat 1 (static): ") for ln in lines)
    # A random player dies by its own bombs; every death is counted under one cause.
    assert "died by own bomb" in out.output
    bad = CliRunner().invoke(main, ["analyze", "endings", "--agents", "nosuch,static",
                                    "--games", "1", "--no-progress"])
    assert bad.exit_code != 0 and "nosuch" in bad.output


def test_own_lingering_flames_are_its_own_and_two_deaths_on_one_step_are_both_kept():
    # Agent 0 walks right into flames its own bomb left (no blast this step: only the
    # replay's burned_by names the owner); in the same step agent 1, beside a bomb of agent
    # 0's that goes off, dies by another's bomb. The game is a tie with two deaths.
    s = make_state("""
        # # # # # # # #
        # 0 * # # # # #
        # # # # # # # #
        # # # # # # # #
        # # # # # # # #
        # # # # # 1 b #
        # # # # # # # #
        # # # # # # # #
    """, config="mini", flames=[flame(1, 2, life=2, owners=(0,))],
        bombs=[bomb(5, 6, life=1, strength=2, owner=0)])
    from env.constants import RIGHT
    rep = from_actions(s, [(RIGHT, STOP)])
    assert rep.result["result"] == "Tie"
    deaths = deaths_of(rep)
    assert [(d.slot, d.step, d.cause) for d in deaths] == [(0, 1, OWN), (1, 1, OTHER)]
    assert deaths[0].nearest == deaths[1].nearest == (8,)
    assert outcome_of(rep, 0) == outcome_of(rep, 1) == "tie"
