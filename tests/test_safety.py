"""The action filter (`env.agents.safety`): drawn situations, each checked against the real game
step, and real games in which an agent that only takes safe actions never dies."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from env import get_config, new_game, step
from env.constants import DOWN, LAY_BOMB, LEFT, RIGHT, STOP, UP
from env.observe import observe
from env.agents.safety import safe_actions
from env.state import State

from boards import bomb, flame, make_state


def safe_set(state: State, agent_id: int = 0) -> set[int]:
    return {int(a) for a in np.flatnonzero(safe_actions(observe(state, agent_id)))}


def survives_some_continuation(state: State, first: int, moves: int) -> bool:
    """Exhaustive over the agent's own moves (everyone else stands still): is there a
    sequence starting with ``first`` after which agent 0 is alive ``moves`` steps later?
    Paths that reach equal states are merged, which keeps the search small."""
    def successors(s: State, actions) -> set[State]:
        out = set()
        for a in actions:
            joint = [STOP] * len(s.agents)
            joint[0] = a
            nxt = step(s, joint).state
            if nxt.agents[0].alive:
                out.add(nxt)
        return out

    frontier = successors(state, [first])
    for _ in range(moves - 1):
        frontier = {n for s in frontier for n in successors(s, (STOP, UP, DOWN, LEFT, RIGHT))}
    return bool(frontier)


@pytest.mark.parametrize("life", [3, 4])
def test_on_its_bomb_at_a_dead_end_the_safe_actions_are_those_that_can_still_escape(life):
    # The only way out of the blast is right, right, down (3 moves). With 3 moves left only
    # RIGHT escapes; with 4 the agent may also wait one step first.
    s = make_state("""
        # # # # # #
        # 0 . . # #
        # # # . # #
        # # # . . #
        # # # # 1 #
        # # # # # #
    """, bombs=[bomb(1, 1, life=life, strength=3, owner=0)], agents={0: dict(ammo=0)})
    expected = {a for a in range(6) if survives_some_continuation(s, a, life + 1)}
    assert expected == ({RIGHT} if life == 3 else {RIGHT, STOP, UP, DOWN, LEFT, LAY_BOMB})
    assert safe_set(s) == expected


def test_walking_into_flames_is_unsafe_and_a_dying_flame_is_passable():
    burning = make_state("""
        # # # # # #
        # 0 * . . #
        # # # # . #
        # # # # . #
        # # # # 1 #
        # # # # # #
    """, flames=[flame(1, 2, life=2)])
    assert RIGHT not in safe_set(burning)
    assert STOP in safe_set(burning)
    assert not step(burning, [RIGHT, 0]).state.agents[0].alive
    # Internal life 0: removed before the next move, and the only escape from the bomb.
    dying = make_state("""
        # # # # # #
        # 0 * . . #
        # # # # . #
        # # # # . #
        # # # # 1 #
        # # # # # #
    """, bombs=[bomb(1, 1, life=2, strength=2, owner=0)], flames=[flame(1, 2, life=0)],
        agents={0: dict(ammo=0)})
    assert safe_set(dying) == {RIGHT}
    assert survives_some_continuation(dying, RIGHT, 4)


def test_a_bomb_is_safe_to_lay_only_where_its_blast_leaves_a_way_out():
    corridor = """
        # # # # # # # #
        # 0 . . . . . #
        # + # # # # # #
        # . . . . . 1 #
        # # # # # # # #
        # # # # # # # #
        # # # # # # # #
        # # # # # # # #
    """
    strong = make_state(corridor, agents={0: dict(blast_strength=10)})
    assert LAY_BOMB not in safe_set(strong)
    assert not survives_some_continuation(strong, LAY_BOMB, 10)
    weak = make_state(corridor)
    assert LAY_BOMB in safe_set(weak)


def test_with_nothing_burning_every_action_is_safe_and_blocked_moves_are_stays():
    s = make_state("""
        # # # # #
        # 0 . . #
        # . # . #
        # . . 1 #
        # # # # #
    """)
    assert safe_set(s) == {STOP, UP, DOWN, LEFT, RIGHT, LAY_BOMB}


def test_when_nothing_is_safe_the_longest_lasting_actions_are_allowed():
    # Boxed in on its own bomb about to go off: every action dies; none is filtered out
    # more than the others, so the filter still leaves a choice.
    s = make_state("""
        # # # #
        # 0 # #
        # # 1 #
        # # # #
    """, bombs=[bomb(1, 1, life=1, strength=2, owner=0)], agents={0: dict(ammo=0)})
    mask = safe_actions(observe(s, 0))
    assert mask.any()
    assert all(not survives_some_continuation(s, a, 2) for a in range(6))


def test_a_random_agent_that_takes_only_safe_actions_never_dies_against_static():
    config = get_config("mini")
    rng = np.random.default_rng(0)
    wins = 0
    for game in range(12):
        s = new_game(config, 1000 + game)
        me = game % 2
        while True:
            allowed = np.flatnonzero(safe_actions(observe(s, me)))
            actions = [STOP, STOP]
            actions[me] = int(rng.choice(allowed))
            result = step(s, actions)
            s = result.state
            assert s.agents[me].alive, f"game {game} step {s.step_count}: died"
            if result.done:
                wins += result.rewards[me] > 0
                break
    assert wins >= 6  # the filter alone makes random play kill a static opponent often


def test_the_filter_agrees_with_an_exhaustive_search_in_drawn_states():
    # States from random play with bombs about: whatever the filter allows survives the
    # next 13 steps (a fuse and its flames) for some sequence of the agent's own moves
    # (others stand still), and whatever it forbids dies in every such sequence.
    config = get_config("mini")
    rng = np.random.default_rng(3)
    checked = 0
    for game in itertools.count():
        if checked >= 25 or game > 200:
            break
        s = new_game(config, 77 + game)
        for _ in range(60):
            mask = safe_actions(observe(s, 0))
            if s.bombs and rng.random() < 0.3 and checked < 25:
                for a in range(6):
                    # Exact both ways for an agent that cannot kick (kicks are not planned).
                    if mask[a] or not s.agents[0].can_kick:
                        assert survives_some_continuation(s, a, 13) == mask[a], \
                            (game, s.step_count, a)
                checked += 1
            a = int(rng.choice(np.flatnonzero(mask)))
            result = step(s, [a, STOP])
            s = result.state
            if result.done:
                break
    assert checked >= 25


def test_the_safe_random_agent_plays_only_allowed_actions():
    from env.agents import make_agent

    agent = make_agent("safe-random", seed=0)
    s = make_state("""
        # # # # # #
        # 0 . . # #
        # # # . # #
        # # # . . #
        # # # # 1 #
        # # # # # #
    """, bombs=[bomb(1, 1, life=3, strength=3, owner=0)], agents={0: dict(ammo=0)})
    agent.init_agent(0, s.config)
    assert {agent.act(observe(s, 0)) for _ in range(20)} == {RIGHT}


def test_the_safe_static_agent_waits_and_steps_out_of_a_known_blast_only():
    from env.agents import make_agent

    agent = make_agent("safe-static", seed=0)
    quiet = make_state("""
        # # # # # #
        # 0 . . # #
        # # # . # #
        # # # . . #
        # # # # 1 #
        # # # # # #
    """)
    agent.init_agent(0, quiet.config)
    assert {agent.act(observe(quiet, 0)) for _ in range(20)} == {STOP}  # it waits
    threatened = make_state("""
        # # # # # #
        # 0 . . # #
        # # # . # #
        # # # . . #
        # # # # 1 #
        # # # # # #
    """, bombs=[bomb(1, 1, life=3, strength=3, owner=0)], agents={0: dict(ammo=0)})
    assert {agent.act(observe(threatened, 0)) for _ in range(20)} == {RIGHT}
    waits = make_state("""
        # # # # # #
        # 0 . . # #
        # # # . # #
        # # # . . #
        # # # # 1 #
        # # # # # #
    """, bombs=[bomb(1, 1, life=4, strength=3, owner=0)], agents={0: dict(ammo=0)})
    assert agent.act(observe(waits, 0)) == STOP  # one step to spare: it waits still
