"""The learner's reward sequence around its death, in every game type (issue 8, item 1).

A death ends the learner's episode; what it is worth must be what the game scores: -1 at once
in FFA and OneVsOne/mini, and in a team game, where the dead player's teammate plays on, the
team's final result (discounted per step played out), never the 0 a team game gives while
the game is undecided."""
from __future__ import annotations

import pytest

from boards import bomb, flame, make_state
from env.constants import LAY_BOMB, LEFT, STOP
from benchmarks.single_game import collect
from workers.rollout import KernelMatch, Match

# The reference-stepped match and the compiled one the workers use: the same rewards.
MATCHES = pytest.mark.parametrize("kind", [Match, KernelMatch], ids=["python", "kernel"])


def _scripted(actions):
    queue = list(actions)
    return lambda features, state, agent_id: queue.pop(0) if queue else STOP


def _bomb_and_wait(kind, game, discount=1.0, seed=3):
    """The learner lays a bomb and stands on it against static opponents: it dies during
    step 10 by its own blast (every corner start is clear of the others' blasts)."""
    match = kind(game, "static", seed=seed, discount=discount)
    seg = collect(match, _scripted([LAY_BOMB]), t_max=900)
    return match, seg


@MATCHES
@pytest.mark.parametrize("game", ["ffa", "OneVsOne-v0", "mini"])
def test_a_death_costs_minus_one_at_once_in_ffa_and_one_vs_one(kind, game):
    match, seg = _bomb_and_wait(kind, game)
    assert seg.done and len(seg) == 10
    assert seg.rewards.tolist() == [0.0] * 9 + [-1.0]
    [report] = seg.episodes
    assert (report["reward"], report["result"], report["length"]) == (-1.0, "loss", 10)


@MATCHES
def test_a_team_death_is_scored_by_the_team_result_at_the_game_end(kind):
    # Static opponents: after the learner's death its teammate and both enemies stand still
    # until the step limit, which a team game scores -1 for everyone (a tie). The learner's
    # last reward is that -1, discounted once per step played out (800 - 10).
    match, seg = _bomb_and_wait(kind, "team", discount=0.99)
    assert seg.done and len(seg) == 10
    assert seg.rewards[:9].tolist() == [0.0] * 9
    assert seg.rewards[9] == pytest.approx(-(0.99 ** 790), rel=1e-6)
    [report] = seg.episodes
    assert (report["reward"], report["result"], report["length"]) == (-1.0, "tie", 10)
    assert report["suicide"]
    assert match.state.step_count == 0  # the next episode has begun


_TEAM_BOARD = """
    0 . . . . . . . . . .
    . . . . . . . . . . .
    . . . . . . . . . . .
    . . . . . . . . . . .
    . . . . . . . . . . .
    . . . . . 2 . . . . .
    . . . . . . . . . . .
    . . . . . . . . . . .
    . . . . . . . . . . .
    . . . . . . . . . . .
    1 . . . . . . . . . 3
"""


def _team_match(kind, enemy_bombs_owner, discount):
    """Learner 0 stands on a bomb that goes off next step; enemies 1 and 3 stand on bombs
    of ``enemy_bombs_owner`` that go off during step 3 (static agents never move)."""
    match = kind("team", "static", seed=0, discount=discount)
    match.learner = 0
    match.state = make_state(_TEAM_BOARD, config="team",
                             bombs=[bomb(0, 0, life=1, owner=0),
                                    bomb(10, 0, life=3, owner=enemy_bombs_owner),
                                    bomb(10, 10, life=3, owner=enemy_bombs_owner)])
    return match


@MATCHES
def test_a_dead_learner_whose_teammate_wins_gets_the_win(kind):
    # Before the fix this step gave 0 and the report a loss with reward 0: dying was worth
    # more than any outcome but a win, and here it even was a win.
    match = _team_match(kind, enemy_bombs_owner=2, discount=0.9)
    reward, report = match.advance(STOP)
    assert reward == pytest.approx(0.9 ** 2)  # the game ends 2 steps after the death
    assert report == {"reward": 1.0, "length": 1, "result": "win", "suicide": True,
                      "frames": 1, "suicide_blast": True, "lapse": 0.0}


@MATCHES
def test_a_dead_learner_whose_team_loses_later_gets_the_loss(kind):
    # Same picture, but the teammate dies during step 3 (its own bomb there) while the
    # enemies live: the team loses two steps after the learner's death.
    match = kind("team", "static", seed=0, discount=0.9)
    match.learner = 0
    match.state = make_state(_TEAM_BOARD, config="team",
                             bombs=[bomb(0, 0, life=1, owner=0), bomb(5, 5, life=3, owner=2)])
    reward, report = match.advance(STOP)
    assert reward == pytest.approx(-(0.9 ** 2))
    assert (report["reward"], report["result"]) == (-1.0, "loss")


@MATCHES
def test_a_living_learner_in_a_team_game_plays_on_when_its_teammate_dies(kind):
    # Agent 2's bomb kills agent 2 next step; the learner (0) lives: no episode end, reward 0.
    match = kind("team", "static", seed=0)
    match.learner = 0
    match.state = make_state(_TEAM_BOARD, config="team", bombs=[bomb(5, 5, life=1, owner=2)])
    reward, report = match.advance(STOP)
    assert (reward, report) == (0.0, None)
    assert not match.state.agents[2].alive and match.state.agents[0].alive


@MATCHES
def test_walking_into_its_own_flames_is_reported_as_a_suicide(kind):
    # Issue 8 item 3: the learner's bomb went off last step; it walks back into the flames.
    # The paper counts that as a suicide; the blast-only count (kept as suicide_blast) does not.
    match = kind("mini", "static", seed=0)
    match.learner = 0
    match.state = make_state("""
        . . . . . . . .
        . * * * 0 . . .
        . . * . . . . .
        . . . . . . . .
        . . . . . . . .
        . . . . . . . .
        . . . . . . 1 .
        . . . . . . . .
    """, config="mini", flames=[flame(1, c, life=1, owners=[0]) for c in (1, 2, 3)]
        + [flame(2, 2, life=1, owners=[0])])
    reward, report = match.advance(LEFT)
    assert reward == -1.0
    assert (report["result"], report["suicide"], report["suicide_blast"]) == ("loss", True, False)
