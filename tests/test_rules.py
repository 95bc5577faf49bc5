"""One test per rule case of ``docs/rules.md`` ("One step, in order"), each board drawn as
ASCII art and every outcome asserted exactly: the board, positions, bomb and flame lists.

Actions: 0 stop, 1 up, 2 down, 3 left, 4 right, 5 bomb. Bomb and flame lives are the
internal ones (a bomb shows 9 after the step that laid it; a new flame has life 2).
"""
from __future__ import annotations

import pytest

from boards import (bomb, bombs_rc, draw, flame, flames_rc, make_state, normalize, picture, pos,
                    run, small_config)
from env.constants import DOWN, LAY_BOMB, LEFT, RIGHT, STOP, UP, GameType, Result
from env.observe import observe
from env.rules import outcome, step


def assert_picture(state, expected: str) -> None:
    assert picture(state) == normalize(expected), "\n" + picture(state)


# --- 2. agent intents: moves and laying bombs --------------------------------------------


def test_moves_are_blocked_by_walls_and_the_edge_only():
    s = make_state("""
        0 # . .
        + . . .
        . . . .
        . . . 1
    """)
    r = step(s, [UP, RIGHT]).state       # off the board / onto passage
    assert (pos(r, 0), pos(r, 1)) == ((0, 0), (3, 3))
    assert pos(step(s, [RIGHT, DOWN]).state, 0) == (0, 0)   # rigid; agent 1 off the board
    assert pos(step(s, [DOWN, STOP]).state, 0) == (0, 0)    # wood
    r = step(s, [STOP, UP]).state
    assert_picture(r, """
        0 # . .
        + . . .
        . . . 1
        . . . .
    """)


def test_an_agent_may_follow_another_into_the_cell_it_leaves():
    s = make_state("""
        . . . . .
        . 0 1 . .
        . . . . .
        . . . . .
        . . . . .
    """)
    r = step(s, [RIGHT, RIGHT]).state
    assert (pos(r, 0), pos(r, 1)) == ((1, 2), (1, 3))


def test_laying_a_bomb_keeps_the_agent_on_it_and_shows_the_agent():
    s = make_state("""
        . . . .
        . 0 . .
        . . . .
        . . . 1
    """, agents={0: dict(ammo=2, blast_strength=3)})
    r = step(s, [LAY_BOMB, STOP]).state
    assert bombs_rc(r) == [((1, 1), 9, 3, 0, 0)]
    assert r.agents[0].ammo == 1 and pos(r, 0) == (1, 1)
    assert_picture(r, """
        . . . .
        . 0 . .
        . . . .
        . . . 1
    """)
    r = step(r, [DOWN, STOP]).state
    assert_picture(r, """
        . . . .
        . b . .
        . 0 . .
        . . . 1
    """)
    assert bombs_rc(r) == [((1, 1), 8, 3, 0, 0)]


def test_no_bomb_without_ammo_or_on_a_cell_that_already_has_one():
    s = make_state("""
        . . . .
        . 0 . .
        . . . .
        . . . 1
    """, agents={0: dict(ammo=0)})
    r = step(s, [LAY_BOMB, STOP]).state
    assert r.bombs == () and r.agents[0].ammo == 0
    s = make_state("""
        . . . .
        . 0 . .
        . . . .
        . . . 1
    """, agents={0: dict(ammo=1)}, bombs=[bomb(1, 1, life=5, owner=1)])
    r = step(s, [LAY_BOMB, STOP]).state
    assert bombs_rc(r) == [((1, 1), 4, 2, 0, 1)] and r.agents[0].ammo == 1


def test_dead_agents_actions_are_ignored():
    s = make_state("""
        . . . .
        . . . .
        . . . .
        . . . 1
    """, dead={0: (1, 1)}, agents={0: dict(ammo=1)})
    r = step(s, [LAY_BOMB, STOP]).state
    assert r.bombs == () and r.agents[0].ammo == 1 and pos(r, 0) == (1, 1)
    assert step(s, [99, STOP]).state == r
    with pytest.raises(ValueError, match="not in 0..5"):
        step(s, [STOP, 6])


# --- 3. bomb intents ----------------------------------------------------------------------


def test_a_moving_bomb_stops_at_walls_power_ups_and_the_edge():
    s = make_state("""
        b . . b
        . b # .
        . b k .
        . . . 1
    """, dead={0: (3, 0)}, bombs=[
        bomb(0, 0, life=8, direction=UP),      # edge
        bomb(1, 1, life=8, direction=RIGHT),   # rigid
        bomb(2, 1, life=8, direction=RIGHT),   # power-up
        bomb(0, 3, life=8, direction=DOWN),    # passage: moves
    ])
    r = step(s, [STOP, STOP]).state
    assert bombs_rc(r) == [((0, 0), 7, 2, 0, 0), ((1, 1), 7, 2, 0, 0), ((2, 1), 7, 2, 0, 0),
                           ((1, 3), 7, 2, DOWN, 0)]
    assert_picture(r, """
        b . . .
        . b # b
        . b k .
        . . . 1
    """)


def test_a_bomb_slides_into_the_cell_an_agent_leaves():
    s = make_state("""
        . . . . .
        . . 0 b .
        . . . . .
        . . . . 1
        . . . . .
    """, bombs=[bomb(1, 3, life=6, direction=LEFT, owner=1)])
    r = step(s, [UP, STOP]).state
    assert pos(r, 0) == (0, 2)
    assert bombs_rc(r) == [((1, 2), 5, 2, LEFT, 1)]


def test_a_moving_bomb_stops_in_front_of_a_standing_agent():
    s = make_state("""
        . . . . .
        . b 1 . .
        . . . . .
        . . . . .
        0 . . . .
    """, bombs=[bomb(1, 1, life=6, direction=RIGHT, owner=0)])
    r = step(s, [STOP, STOP]).state
    assert bombs_rc(r) == [((1, 1), 5, 2, 0, 0)] and pos(r, 1) == (1, 2)


def test_a_moving_bomb_passes_over_flames_and_explodes_there():
    s = make_state("""
        . . . . .
        . . . . .
        . b * . .
        . . . . .
        0 . . . 1
    """, bombs=[bomb(2, 1, life=6, direction=RIGHT, owner=1)], flames=[flame(2, 2, life=2)])
    r = step(s, [STOP, STOP])
    assert r.state.bombs == () and r.state.agents[1].ammo == 2
    assert flames_rc(r.state) == [((2, 2), 1), ((1, 2), 2), ((2, 1), 2), ((2, 2), 2),
                                  ((2, 3), 2), ((3, 2), 2)]
    assert_picture(r.state, """
        . . . . .
        . . * . .
        . * * * .
        . . * . .
        0 . . . 1
    """)


def test_an_agent_may_follow_a_sliding_bomb_and_bombs_may_follow_each_other():
    s = make_state("""
        . . . . . .
        0 b . . . .
        . . . . . .
        b b . . . .
        . . . . . .
        . . . . . 1
    """, bombs=[bomb(1, 1, life=6, direction=RIGHT, owner=1),
                bomb(3, 0, life=6, direction=RIGHT, owner=1),
                bomb(3, 1, life=6, direction=RIGHT, owner=1)])
    r = step(s, [RIGHT, STOP]).state
    assert pos(r, 0) == (1, 1)
    assert bombs_rc(r) == [((1, 2), 5, 2, RIGHT, 1), ((3, 1), 5, 2, RIGHT, 1),
                           ((3, 2), 5, 2, RIGHT, 1)]


def test_a_blocked_bomb_stops_the_bomb_behind_it():
    # The front bomb stays (wall); the one behind then wants an occupied cell and stays too.
    s = make_state("""
        . . . . .
        b b # . .
        . . . . .
        . . . . .
        0 . . . 1
    """, bombs=[bomb(1, 0, life=6, direction=RIGHT, owner=1),
                bomb(1, 1, life=6, direction=RIGHT, owner=1)])
    r = step(s, [STOP, STOP]).state
    assert bombs_rc(r) == [((1, 0), 5, 2, 0, 1), ((1, 1), 5, 2, 0, 1)]


# --- 4. swaps -----------------------------------------------------------------------------


def test_two_agents_swapping_cells_both_stay():
    s = make_state("""
        . . . .
        . 0 1 .
        . . . .
        . . . .
    """)
    r = step(s, [RIGHT, LEFT]).state
    assert (pos(r, 0), pos(r, 1)) == ((1, 1), (1, 2))
    assert r.board == s.board


def test_two_bombs_swapping_cells_both_stay_and_stop():
    s = make_state("""
        . . . .
        . b b .
        . . . .
        0 . . 1
    """, bombs=[bomb(1, 1, life=5, direction=RIGHT, owner=0),
                bomb(1, 2, life=7, direction=LEFT, owner=1)])
    r = step(s, [STOP, STOP]).state
    assert bombs_rc(r) == [((1, 1), 4, 2, 0, 0), ((1, 2), 6, 2, 0, 1)]


def test_agent_bomb_swap_keeps_the_bomb_and_bounces_the_agent_without_kick():
    s = make_state("""
        . . . .
        . 0 b .
        . . . .
        . . . 1
    """, bombs=[bomb(1, 2, life=5, direction=LEFT, owner=1)])
    r = step(s, [RIGHT, STOP]).state
    assert pos(r, 0) == (1, 1)
    assert bombs_rc(r) == [((1, 2), 4, 2, 0, 1)]
    assert_picture(r, """
        . . . .
        . 0 b .
        . . . .
        . . . 1
    """)


def test_agent_bomb_swap_with_kick_kicks_the_oncoming_bomb_back():
    # The swap only stops the bomb; the agent still wants the bomb's cell, so a kicker kicks.
    s = make_state("""
        . . . . .
        . 0 b . .
        . . . . .
        . . . . 1
        . . . . .
    """, agents={0: dict(can_kick=True)}, bombs=[bomb(1, 2, life=5, direction=LEFT, owner=1)])
    r = step(s, [RIGHT, STOP]).state
    assert pos(r, 0) == (1, 2)
    assert bombs_rc(r) == [((1, 3), 4, 2, RIGHT, 1)]


# --- 5. same-target collisions and cascades ----------------------------------------------


def test_two_agents_wanting_one_cell_both_stay():
    s = make_state("""
        . . . . .
        . 0 . 1 .
        . . . . .
        . . . . .
        . . . . .
    """)
    r = step(s, [RIGHT, LEFT]).state
    assert (pos(r, 0), pos(r, 1)) == ((1, 1), (1, 3))


def test_a_bounce_cascades_down_a_line_of_agents():
    # 1 bounces off the standing 0; the cell 1 stays on is then wanted twice, so 2 bounces.
    s = make_state("""
        . . . . .
        0 1 2 . .
        . . . . .
        . . . . .
        . . . . .
    """)
    r = step(s, [STOP, LEFT, LEFT]).state
    assert [pos(r, i) for i in range(3)] == [(1, 0), (1, 1), (1, 2)]
    # Without the standing agent the whole line moves.
    r = step(s, [UP, LEFT, LEFT]).state
    assert [pos(r, i) for i in range(3)] == [(0, 0), (1, 0), (1, 1)]


def test_two_bombs_wanting_one_cell_both_stay_and_stop():
    s = make_state("""
        . . . . .
        . b . b .
        . . . . .
        . . . . .
        0 . . . 1
    """, bombs=[bomb(1, 1, life=5, direction=RIGHT, owner=0),
                bomb(1, 3, life=6, direction=LEFT, owner=1)])
    r = step(s, [STOP, STOP]).state
    assert bombs_rc(r) == [((1, 1), 4, 2, 0, 0), ((1, 3), 5, 2, 0, 1)]


def test_an_agent_and_a_bomb_wanting_one_cell_both_go_back_without_kick():
    s = make_state("""
        . . 0 . .
        . b . . .
        . . . . .
        . . . . .
        . . . . 1
    """, bombs=[bomb(1, 1, life=5, direction=RIGHT, owner=1)])
    r = step(s, [DOWN, STOP]).state
    assert pos(r, 0) == (0, 2)
    assert bombs_rc(r) == [((1, 1), 4, 2, 0, 1)]


def test_a_kicker_meeting_a_sliding_bomb_kicks_it_along_its_own_direction():
    s = make_state("""
        . . 0 . .
        . b . . .
        . . . . .
        . . . . .
        . . . . 1
    """, agents={0: dict(can_kick=True)}, bombs=[bomb(1, 1, life=5, direction=RIGHT, owner=1)])
    r = step(s, [DOWN, STOP]).state
    assert pos(r, 0) == (1, 2)
    assert bombs_rc(r) == [((2, 2), 4, 2, DOWN, 1)]


def test_an_agent_cannot_walk_onto_a_bomb_or_a_cell_another_agent_stands_on():
    s = make_state("""
        . . . . .
        . 0 b . .
        . 1 . . .
        . . . . .
        . . . . .
    """, bombs=[bomb(1, 2, life=5, owner=1)])
    r = step(s, [RIGHT, STOP]).state
    assert pos(r, 0) == (1, 1) and bombs_rc(r) == [((1, 2), 4, 2, 0, 1)]
    r = step(s, [DOWN, STOP]).state
    assert (pos(r, 0), pos(r, 1)) == ((1, 1), (2, 1))


def test_an_agent_can_leave_its_bomb_but_no_one_else_can_step_on_it():
    s = make_state("""
        . . . . .
        . 0 1 . .
        . . . . .
        . . . . .
        . . . . .
    """, bombs=[bomb(1, 1, life=5, owner=0)])
    r = step(s, [DOWN, LEFT]).state
    assert (pos(r, 0), pos(r, 1)) == ((2, 1), (1, 2))
    assert_picture(r, """
        . . . . .
        . b 1 . .
        . 0 . . .
        . . . . .
        . . . . .
    """)


# --- 6. kicks -----------------------------------------------------------------------------


def test_a_kicked_bomb_moves_one_cell_a_step_until_it_is_blocked():
    s = make_state("""
        . . . . . .
        . 0 b . . #
        . . . . . .
        . . . . . .
        . . . . . .
        . . . . . 1
    """, agents={0: dict(can_kick=True)}, bombs=[bomb(1, 2, life=9, owner=1)])
    r = step(s, [RIGHT, STOP]).state
    assert pos(r, 0) == (1, 2) and bombs_rc(r) == [((1, 3), 8, 2, RIGHT, 1)]
    assert_picture(r, """
        . . . . . .
        . . 0 b . #
        . . . . . .
        . . . . . .
        . . . . . .
        . . . . . 1
    """)
    r = step(r, [STOP, STOP]).state
    assert bombs_rc(r) == [((1, 4), 7, 2, RIGHT, 1)]
    r = step(r, [STOP, STOP]).state
    assert bombs_rc(r) == [((1, 4), 6, 2, 0, 1)]   # the rigid wall stops it
    assert_picture(r, """
        . . . . . .
        . . 0 . b #
        . . . . . .
        . . . . . .
        . . . . . .
        . . . . . 1
    """)


@pytest.mark.parametrize("beyond", ["#", "+", "e", "1"])
def test_a_kick_fails_against_walls_power_ups_and_agents(beyond):
    s = make_state(f"""
        . . . . .
        . 0 b {beyond} .
        . . . . .
        . . . . .
        . . . . {'.' if beyond == '1' else '1'}
    """, agents={0: dict(can_kick=True)}, bombs=[bomb(1, 2, life=5, owner=1)])
    r = step(s, [RIGHT, STOP]).state
    assert pos(r, 0) == (1, 1)
    assert bombs_rc(r) == [((1, 2), 4, 2, 0, 1)]
    assert picture(r) == picture(s)


def test_a_kick_fails_at_the_edge():
    s = make_state("""
        . . . .
        . . 0 b
        . . . .
        . . . 1
    """, agents={0: dict(can_kick=True)}, bombs=[bomb(1, 3, life=5, owner=1)])
    r = step(s, [RIGHT, STOP]).state
    assert pos(r, 0) == (1, 2) and bombs_rc(r) == [((1, 3), 4, 2, 0, 1)]


def test_a_kick_fails_when_another_agent_wants_the_target_cell():
    s = make_state("""
        . . . 1 .
        . 0 b . .
        . . . . .
        . . . . .
        . . . . .
    """, agents={0: dict(can_kick=True)}, bombs=[bomb(1, 2, life=5, owner=1)])
    r = step(s, [RIGHT, DOWN]).state
    assert (pos(r, 0), pos(r, 1)) == ((1, 1), (1, 3))
    assert bombs_rc(r) == [((1, 2), 4, 2, 0, 1)]


def test_a_late_conflict_undoes_a_kick_and_sends_the_kicker_back():
    # 0 kicks the first bomb towards (1,3), which is free when the kick is checked; the second
    # bomb then bounces off the standing agent 1 back onto (1,3), so the kicked bomb cannot
    # go there: it stays, stops, and takes its kicker back with it.
    s = make_state("""
        . . . . .
        . 0 b b 1
        . . . . .
        . . . . .
        . . . . .
    """, agents={0: dict(can_kick=True)},
        bombs=[bomb(1, 2, life=5, owner=1), bomb(1, 3, life=6, direction=RIGHT, owner=1)])
    r = step(s, [RIGHT, STOP]).state
    assert (pos(r, 0), pos(r, 1)) == ((1, 1), (1, 4))
    assert bombs_rc(r) == [((1, 2), 4, 2, 0, 1), ((1, 3), 5, 2, 0, 1)]


def test_a_kicker_sent_back_by_a_late_bounce_takes_its_kick_back():
    # 0 kicks the sliding bomb up from (1,2); 1 leaves (1,2) but bounces off the bomb at
    # (1,3) back onto it, so 0 cannot enter (1,2): 0 stays, and so does the bomb it kicked.
    s = make_state("""
        . . . . .
        . b 1 b .
        . . 0 . .
        . . . . .
        . . . . .
    """, agents={0: dict(can_kick=True)},
        bombs=[bomb(1, 1, life=5, direction=RIGHT, owner=1), bomb(1, 3, life=6, owner=1)])
    r = step(s, [UP, RIGHT]).state
    assert (pos(r, 0), pos(r, 1)) == ((2, 2), (1, 2))
    assert bombs_rc(r) == [((1, 1), 4, 2, 0, 1), ((1, 3), 5, 2, 0, 1)]


def test_kicking_a_bomb_into_flames_explodes_it_at_once_killing_the_kicker():
    s = make_state("""
        . . . . .
        . . . . .
        . 0 b * .
        . . . . .
        . . . . 1
    """, agents={0: dict(can_kick=True, ammo=0)}, bombs=[bomb(2, 2, life=5, owner=0)],
        flames=[flame(2, 3, life=2)])
    r = step(s, [RIGHT, STOP])
    assert r.state.bombs == ()
    assert r.state.agents[0].alive is False and r.state.agents[0].ammo == 1
    assert pos(r.state, 0) == (2, 2)
    assert r.info["deaths"] == {0: [0]}           # its own bomb: a suicide
    assert flames_rc(r.state) == [((2, 3), 1), ((1, 3), 2), ((2, 2), 2), ((2, 3), 2),
                                  ((2, 4), 2), ((3, 3), 2)]
    assert_picture(r.state, """
        . . . . .
        . . . * .
        . . * * *
        . . . * .
        . . . . 1
    """)
    assert r.done and r.rewards == [-1, 1]
    assert r.info["result"] == Result.Win and r.info["winners"] == [1]


# --- 8. pick-ups ---------------------------------------------------------------------------


def test_power_ups_are_picked_up_and_capped():
    s = make_state("""
        . e . r . k
        . 0 . 1 . 2
        . . . . . .
        . . . . . .
        . . . . . .
        . . . . . .
    """, agents={0: dict(ammo=3), 1: dict(blast_strength=5)})
    r = step(s, [UP, UP, UP]).state
    assert [(a.ammo, a.blast_strength, a.can_kick) for a in r.agents] == [
        (4, 2, False), (1, 6, False), (1, 2, True)]
    assert_picture(r, """
        . 0 . 1 . 2
        . . . . . .
        . . . . . .
        . . . . . .
        . . . . . .
        . . . . . .
    """)
    capped = make_state("""
        . e . r
        . 0 . 1
        . . . .
        . . . .
    """, agents={0: dict(ammo=10), 1: dict(blast_strength=10)})
    r = step(capped, [UP, UP]).state
    assert (r.agents[0].ammo, r.agents[1].blast_strength) == (10, 10)


def test_blast_strength_is_capped_at_4_in_the_team_config():
    s = make_state(draw(11, {(1, 1): "0", (0, 1): "r", (9, 1): "1", (9, 9): "2", (1, 9): "3"}),
                   config="team", agents={0: dict(blast_strength=4)})
    r = step(s, [UP, STOP, STOP, STOP]).state
    assert pos(r, 0) == (0, 1) and r.agents[0].blast_strength == 4
    s = s.replace(agents=(s.agents[0]._replace(blast_strength=3),) + s.agents[1:])
    assert step(s, [UP, STOP, STOP, STOP]).state.agents[0].blast_strength == 4


# --- 9.-12. bomb timers, explosions, flames, deaths ---------------------------------------


def test_a_bomb_laid_in_step_t_shows_9_and_explodes_in_step_t_plus_9():
    s = make_state(draw(7, {(3, 3): "0", (6, 6): "1"}))
    r = step(s, [LAY_BOMB, STOP]).state          # step t = 1
    assert r.step_count == 1
    assert observe(r, 0)["bomb_life"][3, 3] == 9 and bombs_rc(r) == [((3, 3), 9, 2, 0, 0)]
    moves = [UP, UP, LEFT, STOP, STOP, STOP, STOP, STOP]
    for k, move in enumerate(moves):
        r = step(r, [move, STOP]).state
        assert bombs_rc(r) == [((3, 3), 8 - k, 2, 0, 0)]
    assert r.step_count == 9 and r.agents[0].ammo == 0
    r = step(r, [STOP, STOP]).state              # step t + 9
    assert r.bombs == () and r.agents[0].ammo == 1
    assert flames_rc(r) == [((2, 3), 2), ((3, 2), 2), ((3, 3), 2), ((3, 4), 2), ((4, 3), 2)]


def test_flames_live_three_observations():
    s = make_state(draw(7, {(3, 3): "b", (0, 0): "0", (6, 6): "1"}),
                   bombs=[bomb(3, 3, life=1)])
    seen = []
    r = s
    for _ in range(4):
        r = step(r, [STOP, STOP]).state
        seen.append((observe(r, 0)["flame_life"][3, 3], r.at(3, 3)))
    assert seen == [(3.0, 4), (2.0, 4), (1.0, 4), (0.0, 0)]


def test_rays_stop_at_the_edge_before_rigid_after_wood_and_burn_power_ups():
    # Strength 4 reaches 3 cells each way: up is stopped by rigid, down flames the wood and
    # stops, left burns the power-up and carries on, right runs off the board.
    s = make_state("""
        . . . . . . .
        . . . . # . .
        . . . . . . .
        . . . e b . .
        . . . . + . .
        . . . . . . .
        0 . . . . . 1
    """, bombs=[bomb(3, 4, life=1, strength=4)], items={(4, 4): "k"})
    r = step(s, [STOP, STOP]).state
    assert_picture(r, """
        . . . . . . .
        . . . . # . .
        . . . . * . .
        . * * * * * *
        . . . . * . .
        . . . . . . .
        0 . . . . . 1
    """)
    assert r.items == ((r.cell(4, 4), 8),)      # still hidden until its flame dies
    r = run(r, [[STOP, STOP]] * 3).state
    assert_picture(r, """
        . . . . . . .
        . . . . # . .
        . . . . . . .
        . . . . . . .
        . . . . k . .
        . . . . . . .
        0 . . . . . 1
    """)
    assert r.items == () and r.flames == ()


def test_a_ray_passes_through_agents_killing_each():
    s = make_state("""
        . . . . .
        b 0 . 2 .
        . . . . .
        . . . . .
        . . . . 1
    """, bombs=[bomb(1, 0, life=1, strength=5, owner=1)])
    r = step(s, [STOP, STOP, STOP])
    assert r.info["deaths"] == {0: [1], 2: [1]}
    assert [a.alive for a in r.state.agents] == [False, True, False]
    assert_picture(r.state, """
        * . . . .
        * * * * *
        * . . . .
        * . . . .
        * . . . 1
    """)
    assert r.done and r.rewards == [-1, 1, -1]


def test_chain_explosions_in_one_step_return_ammo_to_every_owner():
    s = make_state("""
        . . . . . . .
        . b . b . b .
        . . . . . . .
        . . . . . . .
        . . . . . . .
        . . . . . . .
        0 . . . . . 1
    """, agents={0: dict(ammo=0), 1: dict(ammo=0)},
        bombs=[bomb(1, 1, life=1, strength=3, owner=0), bomb(1, 3, life=6, owner=1),
               bomb(1, 5, life=9, owner=0)])
    r = step(s, [STOP, STOP]).state
    # (1,1) reaches (1,3); (1,3) reaches (1,4) only, so (1,5) survives.
    assert bombs_rc(r) == [((1, 5), 8, 2, 0, 0)]
    assert (r.agents[0].ammo, r.agents[1].ammo) == (1, 1)
    assert flames_rc(r) == [((0, 1), 2), ((0, 3), 2), ((1, 0), 2), ((1, 1), 2), ((1, 2), 2),
                            ((1, 3), 2), ((1, 4), 2), ((2, 1), 2), ((2, 3), 2), ((3, 1), 2)]
    assert_picture(r, """
        . * . * . . .
        * * * * * b .
        . * . * . . .
        . * . . . . .
        . . . . . . .
        . . . . . . .
        0 . . . . . 1
    """)


def test_a_chained_ray_still_stops_at_wood_the_first_blast_burned():
    # Rays read the board as it was before this step's explosions: the first bomb burns the
    # wood at (1,3), yet it still stops the second bomb's long ray, so (1,2) is not flamed.
    s = make_state("""
        . . . . . . .
        . . . + b b .
        . . . . . . .
        . . . . . . .
        . . . . . . .
        . . . . . . .
        0 . . . . . 1
    """, bombs=[bomb(1, 4, life=1, owner=0), bomb(1, 5, life=9, strength=5, owner=1)])
    r = step(s, [STOP, STOP]).state
    assert r.bombs == ()
    assert [r.at(1, c) for c in range(7)] == [0, 0, 0, 4, 4, 4, 4]


def test_a_dead_owner_gets_its_ammo_back():
    s = make_state("""
        . . . .
        . . . .
        . . b .
        . . . 1
    """, dead={0: (0, 0)}, agents={0: dict(ammo=0)}, bombs=[bomb(2, 2, life=1, owner=0)])
    r = step(s, [STOP, STOP]).state
    assert r.agents[0].alive is False and r.agents[0].ammo == 1


def test_returned_ammo_is_capped_at_10():
    s = make_state("""
        . . . .
        . . . .
        . . b .
        0 . . 1
    """, agents={0: dict(ammo=10)}, bombs=[bomb(2, 2, life=1, owner=0)])
    assert step(s, [STOP, STOP]).state.agents[0].ammo == 10


def test_walking_into_flames_kills_but_a_dying_flame_does_not():
    s = make_state("""
        . . . . .
        0 * . * 1
        . . . . .
        . . . . .
        . . . . .
    """, flames=[flame(1, 1, life=1), flame(1, 3, life=0)])
    r = step(s, [RIGHT, LEFT])
    assert r.state.agents[0].alive is False and pos(r.state, 0) == (1, 1)
    assert r.state.agents[1].alive is True and pos(r.state, 1) == (1, 3)
    assert r.info["deaths"] == {0: []}          # old flames: no blast of this step
    assert r.info["burned_by"] == {0: []}       # and drawn without owners
    assert_picture(r.state, """
        . . . . .
        . * . 1 .
        . . . . .
        . . . . .
        . . . . .
    """)


def test_walking_into_the_flames_of_ones_own_bomb_is_a_suicide_by_the_papers_count():
    # Agent 0's bomb went off at (1, 2) last step; its flames (owned by 0) burn on. Walking
    # back into them kills it: no blast this step ("deaths" empty, the old count misses it),
    # but the flames are its own ("burned_by"), a suicide by the paper's definition.
    s = make_state("""
        . . . . .
        . * * * 0
        . . * . .
        . . . . .
        . . . . 1
    """, flames=[flame(1, c, life=1, owners=[0]) for c in (1, 2, 3)]
        + [flame(2, 2, life=1, owners=[0])])
    r = step(s, [LEFT, STOP])
    assert r.state.agents[0].alive is False and pos(r.state, 0) == (1, 3)
    assert r.info["deaths"] == {0: []}
    assert r.info["burned_by"] == {0: [0]}
    assert r.done and r.rewards == [-1, 1]


def test_flames_keep_their_owners_as_they_age_and_a_shared_cell_names_every_owner():
    s = make_state("""
        . . . . . . .
        . . . . . . .
        . . b . b . .
        . . . . . . .
        . . . . . . .
        . . . . . . .
        0 . . . . . 1
    """, bombs=[bomb(2, 2, life=1, owner=0), bomb(2, 4, life=1, owner=1)])
    r = step(s, [STOP, STOP]).state
    owners = {f.position: f.owners for f in r.flames}
    assert owners[r.cell(2, 3)] == 0b11          # both rays cover the middle cell
    assert owners[r.cell(2, 1)] == 0b01 and owners[r.cell(2, 5)] == 0b10
    aged = step(r, [STOP, STOP]).state
    assert {f.position: f.owners for f in aged.flames} == owners
    assert {f.life for f in aged.flames} == {1}
    # Walking into that shared cell: the death is blamed on both owners.
    s2 = make_state("""
        . . . . . . .
        . . . . . . .
        . * * * * * .
        . . . 0 . . .
        . . . . . . .
        . . . . . . .
        . . . . . . 1
    """, flames=[flame(2, c, life=1, owners=o) for c, o in
                 ((1, [0]), (2, [0]), (3, [0, 1]), (4, [1]), (5, [1]))])
    r2 = step(s2, [UP, STOP])
    assert r2.info["deaths"] == {0: []} and r2.info["burned_by"] == {0: [0, 1]}


def test_a_blast_on_old_flames_blames_the_old_and_the_new_owners():
    # Agent 0 walks into agent 1's old flames in the very step its own bomb's blast covers
    # that cell too.
    s = make_state("""
        . . . . .
        . . . . .
        . b * 0 .
        . . . . .
        . . . . 1
    """, bombs=[bomb(2, 1, life=1, owner=0)], flames=[flame(2, 2, life=1, owners=[1])])
    r = step(s, [LEFT, STOP])
    assert r.info["deaths"] == {0: [0]}           # this step's blast: its own
    assert r.info["burned_by"] == {0: [0, 1]}     # every flame on the cell


def test_overlapping_flames_on_wood_lose_its_hidden_item():
    s = make_state("""
        . . . . . . .
        . . . . . . .
        . . b + b . .
        . . . . . . .
        . . . . . . .
        . . . . . . .
        0 . . . . . 1
    """, bombs=[bomb(2, 2, life=1, owner=0), bomb(2, 4, life=2, owner=1)],
        items={(2, 3): "r"})
    x = s.cell(2, 3)
    r = step(s, [STOP, STOP]).state              # first blast burns the wood
    assert r.at(2, 3) == 4 and r.items == ((x, 7),) and len(r.bombs) == 1
    r = step(r, [STOP, STOP]).state              # second blast re-flames it
    assert [f.life for f in r.flames if f.position == x] == [1, 2]
    r = step(r, [STOP, STOP]).state
    assert [f.life for f in r.flames if f.position == x] == [0, 1]
    r = step(r, [STOP, STOP]).state              # the first flame dies: item taken, painted over
    assert [f.life for f in r.flames if f.position == x] == [0]
    assert r.at(2, 3) == 4 and r.items == ()
    r = step(r, [STOP, STOP]).state              # the survivor dies: the item is gone
    assert r.at(2, 3) == 0 and r.flames == ()


def test_a_surviving_flame_keeps_its_cell_burning_within_the_step():
    # Two flames share a cell hiding an item; the older dies in this step's first phase and
    # takes the item, but the survivor is drawn again at once, so the cell is flames for the
    # rest of the step: a sliding bomb is not stopped by the item and explodes there.
    s = make_state("""
        . . . . .
        . . . . .
        . b * . .
        . . . . .
        0 . . . 1
    """, bombs=[bomb(2, 1, life=6, direction=RIGHT, owner=1)],
        flames=[flame(2, 2, life=0), flame(2, 2, life=1)], items={(2, 2): "e"})
    r = step(s, [STOP, STOP]).state
    assert r.bombs == () and r.items == ()
    assert flames_rc(r) == [((2, 2), 0), ((1, 2), 2), ((2, 1), 2), ((2, 2), 2), ((2, 3), 2),
                            ((3, 2), 2)]


def test_walking_into_a_cell_whose_item_a_dying_flame_revealed_under_a_live_one_kills():
    s = make_state("""
        . . . . .
        . . . . .
        . . * 0 .
        . . . . .
        . . . . 1
    """, flames=[flame(2, 2, life=0), flame(2, 2, life=1)], items={(2, 2): "e"})
    r = step(s, [LEFT, STOP])
    assert r.state.agents[0].alive is False and r.state.agents[0].ammo == 1   # no pick-up
    assert r.info["deaths"] == {0: []} and r.state.items == ()


def test_a_single_flame_on_wood_reveals_its_item():
    s = make_state("""
        . . . . .
        . . . . .
        . b + . .
        . . . . .
        0 . . . 1
    """, bombs=[bomb(2, 1, life=1)], items={(2, 2): "e"})
    r = run(s, [[STOP, STOP]] * 4).state
    assert r.at(2, 2) == 6 and r.items == () and r.flames == ()


def test_an_agent_standing_on_its_bomb_dies_when_it_explodes():
    s = make_state("""
        . . . .
        . 0 . .
        . . . .
        . . . 1
    """, bombs=[bomb(1, 1, life=1, owner=0)], agents={0: dict(ammo=0)})
    r = step(s, [STOP, STOP])
    assert r.info["deaths"] == {0: [0]} and r.state.agents[0].ammo == 1
    assert r.done and r.rewards == [-1, 1]


def test_paper_corridor_only_the_exit_at_cell_8_can_be_reached():
    # The spec's corridor: a strength-10 bomb on cell 0 burns cells 0..9 of row 1 in step
    # t+9. Count, over all 5^9 move sequences after laying it, those that survive.
    def survivors(exit_col: int) -> int:
        cells = {(0, c): "#" for c in range(11) if c != exit_col}
        cells.update({(2, c): "#" for c in range(11)})
        cells.update({(1, 0): "0", (1, 10): "#", (10, 10): "1"})
        s = make_state(draw(11, cells), agents={0: dict(blast_strength=10)})
        frontier = {step(s, [LAY_BOMB, STOP]).state: 1}
        for _ in range(9):
            nxt: dict = {}
            for state, count in frontier.items():
                for move in (STOP, UP, DOWN, LEFT, RIGHT):
                    r = step(state, [move, STOP]).state
                    nxt[r] = nxt.get(r, 0) + count
            frontier = nxt
        assert sum(frontier.values()) == 5 ** 9
        assert all(not st.bombs for st in frontier)   # it went off in the 9th move's step
        return sum(c for st, c in frontier.items() if st.agents[0].alive)

    assert survivors(8) == 1
    assert survivors(9) == 0


# --- after the step: done, rewards, info --------------------------------------------------


def _one_vs_one(cells, **kw):
    return make_state(draw(8, cells), config="OneVsOne-v0", **kw)


def test_one_vs_one_win_loss_and_running():
    s = _one_vs_one({(1, 1): "0", (1, 2): "b", (6, 6): "1"}, bombs=[bomb(1, 2, life=2, owner=1)])
    r = step(s, [STOP, STOP])
    assert (r.done, r.rewards, r.info) == (False, [0, 0], {"result": Result.Incomplete})
    r = step(r.state, [STOP, STOP])
    assert (r.done, r.rewards) == (True, [-1, 1])
    assert r.info == {"result": Result.Win, "winners": [1], "deaths": {0: [1]},
                      "burned_by": {0: [1]}}


def test_one_vs_one_both_dying_together_is_a_tie_with_zero_rewards():
    s = _one_vs_one({(1, 1): "0", (1, 2): "b", (1, 3): "1"}, bombs=[bomb(1, 2, life=1, owner=1)])
    r = step(s, [STOP, STOP])
    assert (r.done, r.rewards) == (True, [0, 0])
    assert r.info == {"result": Result.Tie, "deaths": {0: [1], 1: [1]},
                      "burned_by": {0: [1], 1: [1]}}


def test_max_steps_gives_everyone_minus_one_and_a_tie():
    s = _one_vs_one({(1, 1): "0", (6, 6): "1"}, step_count=798)
    r = step(s, [STOP, STOP])
    assert (r.state.step_count, r.done, r.rewards) == (799, False, [0, 0])
    r = step(r.state, [STOP, STOP])
    assert (r.state.step_count, r.done, r.rewards) == (800, True, [-1, -1])
    assert r.info == {"result": Result.Tie}


def test_a_death_in_the_last_step_still_wins():
    s = _one_vs_one({(1, 1): "0", (1, 2): "b", (6, 6): "1"}, bombs=[bomb(1, 2, life=1, owner=1)],
                    step_count=799)
    r = step(s, [STOP, STOP])
    assert (r.done, r.rewards, r.info["result"], r.info["winners"]) == (True, [-1, 1],
                                                                        Result.Win, [1])


def _four(config, bombs=(), **kw):
    cells = {(1, 1): "0", (9, 1): "1", (9, 9): "2", (1, 9): "3"}
    for b in bombs:
        cells[(b.row, b.col)] = "b"
    return make_state(draw(11, cells), config=config, bombs=bombs, **kw)


def test_ffa_rewards_done_and_info():
    s = _four("ffa", bombs=[bomb(9, 2, life=1, owner=0)])
    r = step(s, [STOP] * 4)
    assert (r.done, r.rewards, r.info["result"]) == (False, [0, -1, 0, 0], Result.Incomplete)
    # A training agent's death ends the game; with several alive it is a tie.
    done, rewards, info = outcome(r.state, training_agent=1)
    assert (done, rewards, info) == (True, [0, -1, 0, 0], {"result": Result.Tie})
    assert outcome(r.state, training_agent=0)[0] is False
    s = _four("ffa", bombs=[bomb(9, 2, life=1, owner=0), bomb(9, 8, life=1, owner=0),
                            bomb(1, 8, life=1, owner=0)])
    r = step(s, [STOP] * 4)
    assert (r.done, r.rewards) == (True, [1, -1, -1, -1])
    assert r.info["result"] == Result.Win and r.info["winners"] == [0]


def test_ffa_at_max_steps_all_get_minus_one_even_the_dead():
    s = _four("ffa", bombs=[bomb(9, 2, life=1, owner=0)], step_count=799)
    r = step(s, [STOP] * 4)
    assert (r.done, r.rewards, r.info["result"]) == (True, [-1, -1, -1, -1], Result.Tie)


def test_team_rewards_done_and_info():
    s = _four("team", bombs=[bomb(9, 2, life=1, owner=0)])
    r = step(s, [STOP] * 4)                      # one of team (1, 3) dies: the game goes on
    assert (r.done, r.rewards, r.info["result"]) == (False, [0, 0, 0, 0], Result.Incomplete)
    s = _four("team", bombs=[bomb(9, 2, life=1, owner=0), bomb(1, 8, life=1, owner=0)])
    r = step(s, [STOP] * 4)                      # team (1, 3) is wiped out
    assert (r.done, r.rewards) == (True, [1, -1, 1, -1])
    assert r.info["result"] == Result.Win and r.info["winners"] == [0, 2]
    s = _four("team", bombs=[bomb(1, 2, life=1, owner=0), bomb(9, 2, life=1, owner=0),
                             bomb(9, 8, life=1, owner=0), bomb(1, 8, life=1, owner=0)])
    r = step(s, [STOP] * 4)                      # everyone dies
    assert (r.done, r.rewards, r.info["result"]) == (True, [-1, -1, -1, -1], Result.Tie)
    s = _four("team", step_count=799)
    r = step(s, [STOP] * 4)
    assert (r.done, r.rewards, r.info) == (True, [-1, -1, -1, -1], {"result": Result.Tie})


def test_team_win_needs_only_one_survivor_of_the_team():
    s = _four("team", bombs=[bomb(1, 2, life=1, owner=1), bomb(9, 2, life=1, owner=0),
                             bomb(1, 8, life=1, owner=0)])
    r = step(s, [STOP] * 4)                      # only agent 2 is left
    assert (r.done, r.rewards) == (True, [1, -1, 1, -1])
    assert r.info["winners"] == [0, 2]


def test_small_config_max_steps_applies():
    cfg = small_config(4, 2, GameType.OneVsOne, max_steps=3)
    s = make_state("""
        0 . . .
        . . . .
        . . . .
        . . . 1
    """, config=cfg)
    r = run(s, [[STOP, STOP]] * 3)
    assert (r.done, r.rewards, r.info) == (True, [-1, -1], {"result": Result.Tie})
