"""The rule-based opponent: drawn situations (each checked against the real game step),
its escape model against the rules' timing, determinism, and its match figures."""
from __future__ import annotations

import dataclasses
import time

import pytest

from env.agents import make_agent
from env.config import get_config
from env.agents.rule_based import RuleBasedAgent, danger, read_observation
from env.constants import DOWN, LAY_BOMB, LEFT, RIGHT, STOP, UP
from env.observe import observe
from env.play import play_game, run_games
from env.rules import step
from env.state import State

from boards import bomb, flame, make_state


def agent_for(state: State, agent_id: int = 0, seed: int = 0) -> RuleBasedAgent:
    agent = RuleBasedAgent(seed)
    agent.init_agent(agent_id, state.config)
    agent.reset()
    return agent


def first_action(state: State, agent_id: int = 0, seed: int = 0) -> int:
    return agent_for(state, agent_id, seed).act(observe(state, agent_id))


def actions_over_seeds(state: State, seeds: int = 20) -> set[int]:
    return {first_action(state, seed=s) for s in range(seeds)}


def play_out(state: State, steps: int, seed: int = 0) -> State:
    """Agent 0 is rule-based, every other agent stands still; returns the last state."""
    agent = agent_for(state, 0, seed)
    for _ in range(steps):
        actions = [0] * len(state.agents)
        if state.agents[0].alive:
            actions[0] = agent.act(observe(state, 0))
        state = step(state, actions).state
    return state


def cell_of(state: State, agent_id: int = 0) -> tuple[int, int]:
    return state.rc(state.agents[agent_id].position)


# --- (1) escaping -------------------------------------------------------------------------

def test_steps_out_of_a_bomb_line_and_survives():
    s = make_state("""
        # # # # # # #
        # . . . . 1 #
        # . # . # . #
        # . . 0 b . #
        # . # . # . #
        # . . . . . #
        # # # # # # #
    """, bombs=[bomb(3, 4, life=3, strength=3, owner=1)])
    for seed in range(10):
        assert first_action(s, seed=seed) in (UP, DOWN)
        end = play_out(s, 8, seed)
        assert end.agents[0].alive


def test_leaves_its_own_bomb_by_the_only_route_in_time():
    # Standing on its bomb (life 4) at the end of a corridor: the only way out of the blast
    # is 2 cells right then down.
    s = make_state("""
        # # # # # #
        # 0 . . # #
        # # # . # #
        # # # . . #
        # # # # 1 #
        # # # # # #
    """, bombs=[bomb(1, 1, life=4, strength=3, owner=0)], agents={0: dict(ammo=0)})
    assert actions_over_seeds(s) == {RIGHT}
    end = play_out(s, 4)
    assert end.agents[0].alive and end.agents[0].ammo == 1  # its bomb went off


def test_crosses_a_flame_that_dies_out_this_step():
    # The flame at (1,2) has internal life 0: it is removed at the start of the next step,
    # so moving onto it now is safe, and it is the only escape from the bomb (life 2).
    s = make_state("""
        # # # # # #
        # 0 * . . #
        # # # # . #
        # # # # . #
        # # # # 1 #
        # # # # # #
    """, bombs=[bomb(1, 1, life=2, strength=2, owner=0)], flames=[flame(1, 2, life=0)],
        agents={0: dict(ammo=0)})
    assert actions_over_seeds(s) == {RIGHT}
    assert play_out(s, 6).agents[0].alive


def test_waits_for_a_burning_cell_instead_of_walking_into_it():
    # The only exit burns for two more steps; the agent's cell is out of every blast.
    s = make_state("""
        # # # # # #
        # 0 * . . #
        # # # # . #
        # # # # . #
        # # # # 1 #
        # # # # # #
    """, flames=[flame(1, 2, life=2)])
    assert actions_over_seeds(s) == {STOP}
    state = s
    agent = agent_for(s)
    for _ in range(3):  # the flame burns after steps 1 and 2, gone in step 3
        action = agent.act(observe(state, 0))
        state = step(state, [action, 0]).state
        assert state.agents[0].alive


def test_prefers_the_side_it_can_reach_before_the_blast():
    # A bomb of life 2 fills row 3; left of the agent the nearest exit is 2 moves away
    # (then up), right of it 3 moves: only going left survives.
    s = make_state("""
        # # # # # # # # #
        # # . # # # # . #
        # # . # # # # . #
        # . . 0 b . . . #
        # # # # # # # 1 #
        # # # # # # # # #
        # # # # # # # # #
        # # # # # # # # #
        # # # # # # # # #
    """, bombs=[bomb(3, 4, life=3, strength=10, owner=1)])
    assert actions_over_seeds(s) == {LEFT}
    assert play_out(s, 6).agents[0].alive


def test_escapes_a_chain_that_fires_early():
    # Bomb A (life 9) is in the blast of bomb B (life 2): A goes off at step 2, not 9.
    s = make_state("""
        # # # # # # #
        # . # # # . #
        # 0 . b . b #
        # # # # # . #
        # # # # # 1 #
        # # # # # # #
        # # # # # # #
    """, bombs=[bomb(2, 3, life=9, strength=3, owner=1), bomb(2, 5, life=2, strength=3, owner=1)])
    d = danger(read_observation(observe(s, 0)))
    n = s.config.board_size
    assert d.fire[2] >> (2 * n + 1) & 1  # A's blast reaches the agent's cell at step 2
    assert actions_over_seeds(s) == {UP}
    assert play_out(s, 6).agents[0].alive


def test_fire_passes_wood_burnt_by_an_earlier_blast():
    # B (life 2) burns the wood at (1,3); A (life 5) then reaches past it to (1,4).
    s = make_state("""
        # # # # # # #
        # b . + . . #
        # # # b # # #
        # # # . # # #
        # # # . # # #
        # 0 . . . 1 #
        # # # # # # #
    """, bombs=[bomb(1, 1, life=5, strength=4, owner=1), bomb(2, 3, life=2, strength=2, owner=1)])
    d = danger(read_observation(observe(s, 0)))
    n = s.config.board_size
    wood, beyond = 1 << (1 * n + 3), 1 << (1 * n + 4)
    assert d.fire[2] & wood and not d.fire[2] & beyond
    assert d.fire[5] & wood and d.fire[5] & beyond


def test_a_bomb_sliding_into_flames_goes_off_there():
    # The bomb at (1,5) slides left (life 8); the flame at (1,3) burns 2 more steps, so the
    # bomb reaches it at step 2 and explodes then, not at step 8.
    s = make_state("""
        # # # # # # #
        # . . * . b #
        # . # . # . #
        # 0 . . . . #
        # # # . # . #
        # # # . . 1 #
        # # # # # # #
    """, bombs=[bomb(1, 5, life=8, strength=2, direction=LEFT, owner=1)],
        flames=[flame(1, 3, life=2)])
    d = danger(read_observation(observe(s, 0)))
    n = s.config.board_size
    beside = 1 << (1 * n + 2)  # reached only by a blast centred on (1,3)
    assert d.fire[2] & beside
    assert not any(f & beside for f in d.fire[5:])
    end = s
    for _ in range(2):
        end = step(end, [0, 0]).state
    assert not end.bombs and end.board[1 * n + 2] == 4  # the real step agrees


def test_dodges_a_sliding_bomb():
    s = make_state("""
        # # # # # # #
        # . . . . . #
        # 0 . . . b #
        # . . . . . #
        # . . . . 1 #
        # . . . . . #
        # # # # # # #
    """, bombs=[bomb(2, 5, life=4, strength=2, direction=LEFT, owner=1)])
    for seed in range(10):
        assert first_action(s, seed=seed) in (UP, DOWN)
        assert play_out(s, 9, seed).agents[0].alive


def test_wary_escape_avoids_the_corridor_an_enemy_can_close():
    # Its own bomb (life 6) fills row 2. Both ends of the row lead out in 4 moves, but the
    # enemy at (3,1) can step into (2,1) first: the wary agent goes right, while the plain
    # one (bombs only) sees both ways as equal.
    s = make_state("""
        # # # # # # # # #
        # . # # # # # . #
        # . . . 0 . . . #
        # 1 # # # # # . #
        # # # # # # # . #
        # # # # # # # # #
        # # # # # # # # #
        # # # # # # # # #
        # # # # # # # # #
    """, bombs=[bomb(2, 4, life=6, strength=5, owner=0)], agents={0: dict(ammo=0)})

    def choices(wariness: int) -> set[int]:
        seen = set()
        for seed in range(16):
            agent = RuleBasedAgent(seed, wariness=wariness)
            agent.init_agent(0, s.config)
            seen.add(agent.act(observe(s, 0)))
        return seen

    assert choices(2) == {RIGHT}
    assert choices(0) == {LEFT, RIGHT}


def test_errands_do_not_cross_a_blast_line():
    # The power-up is two steps right, but the only way there crosses a bomb's line.
    s = make_state("""
        # # # # # # #
        # . . . . . #
        # . . # . . #
        # 0 . k . . #
        # . . # . . #
        # . b . . 1 #
        # # # # # # #
    """, bombs=[bomb(5, 2, life=9, strength=3, owner=1)])
    assert RIGHT not in actions_over_seeds(s)
    assert RIGHT in actions_over_seeds(make_state("""
        # # # # # # #
        # . . . . . #
        # . . # . . #
        # 0 . k . . #
        # . . # . . #
        # . . . . 1 #
        # # # # # # #
    """))


def test_agent_specs_take_a_wariness():
    assert make_agent("rule-based").wariness == 2
    assert make_agent("rule-based:0", seed=1).wariness == 0
    with pytest.raises(ValueError, match="wariness"):
        make_agent("rule-based:lots")
    with pytest.raises(ValueError, match="wariness"):
        make_agent("rule-based:-1")


def test_predicted_fire_matches_the_real_game_when_everyone_stands_still():
    # Positions with bombs from real games; the prediction from agent 0's observation must
    # be exactly the flames the simulator draws step by step while nobody moves or bombs
    # (a superset where a bomb slides, since the agent cannot know where it will stop).
    from env.constants import FLAMES
    short_mini = dataclasses.replace(get_config("mini"), max_steps=120)
    checked = 0
    for game in range(4):
        agents = [make_agent("rule-based:0", seed=game), make_agent("rule-based", seed=50 + game)]
        states = []
        play_game(short_mini, agents, seed=game, render=lambda st, _r: states.append(st))
        for st in states[::2]:
            if not st.bombs or not st.agents[0].alive:
                continue
            d = danger(read_observation(observe(st, 0)))
            sliding = any(b.moving_direction for b in st.bombs)
            cur = st
            for t in range(1, d.horizon + 1):
                cur = step(cur, [0] * len(cur.agents)).state
                real = sum(1 << p for p, code in enumerate(cur.board) if code == FLAMES)
                if sliding:
                    assert real & ~d.fire[t] == 0, (game, st.step_count, t)
                else:
                    assert real == d.fire[t], (game, st.step_count, t)
            checked += 1
    assert checked > 30


# --- (2) and (5): bombing only with an escape ---------------------------------------------

def test_bombs_an_adjacent_enemy_when_it_can_get_away():
    s = make_state("""
        # # # # # # #
        # . . . . . #
        # . . . . . #
        # . . 0 1 . #
        # . . . . . #
        # . . . . . #
        # # # # # # #
    """)
    assert actions_over_seeds(s) == {LAY_BOMB}
    end = play_out(s, 14)
    assert end.agents[0].alive and not end.agents[1].alive


def test_does_not_bomb_an_adjacent_enemy_that_blocks_its_only_way_out():
    s = make_state("""
        # # # # # #
        # 0 1 . . #
        # # # # . #
        # # # # . #
        # # # # . #
        # # # # # #
    """)
    actions = actions_over_seeds(s)
    assert LAY_BOMB not in actions


def test_bombs_wood_only_when_the_blast_leaves_a_way_out():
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
    # Strength 10 fills the whole dead-end corridor: no escape, no bomb.
    strong = make_state(corridor, agents={0: dict(blast_strength=10)})
    assert LAY_BOMB not in actions_over_seeds(strong)
    assert play_out(strong, 40).agents[0].alive
    # Strength 2 reaches one cell: two steps along the corridor are out of it.
    weak = make_state(corridor)
    assert actions_over_seeds(weak) == {LAY_BOMB}
    end = play_out(weak, 14)
    assert end.agents[0].alive
    assert end.board[2 * 8 + 1] != 2  # the wood is gone


def test_does_not_lay_a_second_bomb_that_closes_its_escape():
    # Its first bomb (life 5, strength 3) is beside it; a second one here would cover the
    # cell it must flee through in time.
    s = make_state("""
        # # # # # # #
        # . . . . . #
        # # # 0 # # #
        # # # b # # #
        # # # # # # #
        # + . . . 1 #
        # # # # # # #
    """, bombs=[bomb(3, 3, life=5, strength=3, owner=0)], agents={0: dict(ammo=1)})
    for seed in range(10):
        assert first_action(s, seed=seed) != LAY_BOMB
        assert play_out(s, 10, seed).agents[0].alive


# --- (3), (4), (6), (7): moving -----------------------------------------------------------

def test_chases_an_enemy_three_steps_away():
    s = make_state("""
        # # # # # # #
        # 0 . . 1 . #
        # # # # # . #
        # . . . . . #
        # . . . . . #
        # . . . . . #
        # # # # # # #
    """)
    assert actions_over_seeds(s) == {RIGHT}


def test_goes_for_a_power_up_two_steps_away():
    s = make_state("""
        # # # # # # #
        # . . . . . #
        # . . . . . #
        # 0 . k . . #
        # . . . . . #
        # . . . . 1 #
        # # # # # # #
    """)
    assert actions_over_seeds(s) == {RIGHT}
    end = play_out(s, 2)
    assert end.agents[0].can_kick


def test_walks_to_wood_only_with_a_bomb_in_hand():
    picture = """
        # # # # # # #
        # . . . . . #
        # . . . . . #
        # 0 . + . . #
        # . . . . . #
        # . . . . 1 #
        # # # # # # #
    """
    assert actions_over_seeds(make_state(picture)) == {RIGHT}
    assert len(actions_over_seeds(make_state(picture, agents={0: dict(ammo=0)}))) > 1


def test_wanders_without_standing_still_or_going_back():
    s = make_state("""
        # # # # # # #
        # . . . . . #
        # . # # # . #
        # . # # # . #
        # . # # # . #
        # 0 . . . . #
        # # # # # # #
    """)  # alone on a ring: nothing to chase, collect or blow up
    for seed in range(5):
        agent = agent_for(s, seed=seed)
        state, cells = s, [cell_of(s)]
        for _ in range(20):
            action = agent.act(observe(state, 0))
            assert action not in (STOP, LAY_BOMB)
            state = step(state, [action]).state
            cells.append(cell_of(state))
        assert all(a != b for a, b in zip(cells, cells[2:]))  # never straight back
        assert len(set(cells)) == 16  # so it goes all the way round


def test_backs_out_of_a_dead_end_instead_of_waiting():
    s = make_state("""
        # # # # # #
        # . . . 0 #
        # . # # # #
        # . # # # #
        # . # # # #
        # # # # # #
    """)
    # Shown the way in (it sees each cell it passes), then asked at the end: the only move
    # is back onto a recently seen cell, which it takes rather than stand still.
    agent = agent_for(s)
    state = step(s, [LEFT]).state
    state = step(state, [LEFT]).state
    for _ in range(2):
        agent.act(observe(state, 0))
        state = step(state, [RIGHT]).state
    assert cell_of(state) == (1, 4)
    assert agent.act(observe(state, 0)) == LEFT


# --- whole games --------------------------------------------------------------------------

def test_same_seed_same_game_and_other_seeds_differ():
    def game(agent_seed: int):
        agents = [make_agent("rule-based", seed=agent_seed), make_agent("rule-based", seed=99)]
        return play_game(dataclasses.replace(get_config("mini"), max_steps=200), agents, seed=5)

    a, b, c = game(1), game(1), game(2)
    assert a.actions == b.actions and a.steps == b.steps
    assert a.actions != c.actions


def test_reset_forgets_the_cells_seen_last_episode():
    ring = """
        # # # # # # #
        # . . . . . #
        # . # # # . #
        # . # # # . #
        # . # # # . #
        # 0 . . . . #
        # # # # # # #
    """
    s = make_state(ring)
    at_next = step(s, [RIGHT]).state  # (5,2): the way on is right, the way back left

    def choices(reset: bool) -> set[int]:
        seen = set()
        for seed in range(12):
            agent = agent_for(s, seed=seed)
            agent.act(observe(s, 0))
            if reset:
                agent.reset()
            seen.add(agent.act(observe(at_next, 0)))
        return seen

    assert choices(reset=False) == {RIGHT}
    assert choices(reset=True) == {LEFT, RIGHT}


def test_beats_a_static_opponent_without_dying():
    stats = run_games("mini", ["rule-based", "static"], 12, seed=3)
    me = stats.slots[0]
    assert me.wins >= 11 and me.suicides == 0


@pytest.mark.slow
@pytest.mark.parametrize("config", ["OneVsOne-v0", "mini"])
def test_meets_the_reference_figures_against_static(config):
    # The issue: the reference SimpleAgent wins 157 of 200 and dies in 43 on OneVsOne-v0.
    stats = run_games(config, ["rule-based", "static"], 200, seed=0, procs=2)
    me = stats.slots[0]
    print(stats.summary())
    assert me.wins >= 157 and me.deaths <= 43


@pytest.mark.benchmark
def test_decision_speed_against_observation_cost():
    """Decisions per CPU second over real game positions, printed with the cost of building
    the same observations as the baseline (the reference's SimpleAgent: about 2,500/s)."""
    observations, states = [], []
    for g in range(8):
        agents = [make_agent("rule-based", seed=g), make_agent("static")]
        record = play_game("OneVsOne-v0", agents, seed=g, render=lambda st, _r:
                           states.append(st))
        assert record.steps > 0
    observations = [observe(st, 0) for st in states if st.agents[0].alive]
    agent = agent_for(states[0])
    t0 = time.process_time()
    for obs in observations:
        agent.act(obs)
    t1 = time.process_time()
    for st in states:
        observe(st, 0)
    t2 = time.process_time()
    decide_rate = len(observations) / (t1 - t0)
    observe_rate = len(states) / (t2 - t1)
    print(f"rule-based: {decide_rate:,.0f} decisions/s over {len(observations)} positions; "
          f"observe: {observe_rate:,.0f}/s; a decision costs "
          f"{observe_rate / decide_rate:.2f} observations")
    assert decide_rate > 0
