"""The 28 feature planes: exact arrays on ASCII boards, scaling, agent order, fog, and the
tracking of the other agents' abilities against the true game state."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import env
from env.ascii import text_to_board
from env.constants import AGENT0, BOMB, EXTRA_BOMB, FLAMES, LAY_BOMB, LEFT, RIGHT, STOP, UP
from env.features import NUM_PLANES, FeatureEncoder, agent_order
from env.observe import observe
from env.state import AgentState, Bomb, Flame, State


def make_state(text: str, config: str = "OneVsOne-v0", agents=None, bombs=(), flames=(),
               step_count: int = 0) -> State:
    """A state from an ASCII board; agents are read off the board unless given."""
    board, n = text_to_board(text)
    cfg = env.get_config(config)
    assert cfg.board_size == n
    if agents is None:
        agents = []
        for aid in range(cfg.num_agents):
            cell = board.index(AGENT0 + aid) if AGENT0 + aid in board else 0
            agents.append(AgentState(aid, cell, AGENT0 + aid in board, 1, 2, False))
    b = bytearray(board)
    for bomb in bombs:
        if b[bomb.position] < AGENT0:
            b[bomb.position] = BOMB
    return State(cfg, step_count, bytes(b), tuple(agents), tuple(bombs), tuple(flames), ())


BOARD_8 = """
0 . + # e r k .
. # . . . . . .
+ . . . . . . .
# . . . * . . .
. . . . . . . .
. . . . . . . .
. . . . . . . .
. . . . . . . 1
"""


def test_shape_dtype_and_out_is_written_and_returned():
    s = make_state(BOARD_8)
    enc = FeatureEncoder("OneVsOne-v0", 0)
    out = np.full((NUM_PLANES, 8, 8), 7.0, dtype=np.float32)
    res = enc.encode(observe(s, 0), out)
    assert res is out
    assert out.dtype == np.float32 and out.shape == (28, 8, 8)
    fresh = FeatureEncoder("OneVsOne-v0", 0).encode(observe(s, 0))
    np.testing.assert_array_equal(fresh, out)
    assert fresh.min() >= 0.0 and fresh.max() <= 1.0


def test_one_hot_planes_match_the_board_exactly():
    s = make_state(BOARD_8)
    x = FeatureEncoder("OneVsOne-v0", 0).encode(observe(s, 0))
    board = np.frombuffer(s.board, np.uint8).reshape(8, 8)
    for plane, code in enumerate((0, 1, 2, 3, 4, 6, 7, 8)):
        np.testing.assert_array_equal(x[plane], (board == code).astype(np.float32))
    assert x[1, 0, 3] == 1 and x[2, 0, 2] == 1 and x[5, 0, 4] == 1 and x[6, 0, 5] == 1
    assert x[7, 0, 6] == 1 and x[4, 3, 4] == 1
    # Agent cells are in no one-hot plane; each cell is in at most one.
    assert x[0:8, 0, 0].sum() == 0 and x[0:8, 7, 7].sum() == 0
    assert x[0:8].sum(axis=0).max() == 1


def test_agent_planes_are_relative_to_the_observer():
    s = make_state(BOARD_8)
    x0 = FeatureEncoder("OneVsOne-v0", 0).encode(observe(s, 0))
    x1 = FeatureEncoder("OneVsOne-v0", 1).encode(observe(s, 1))
    assert x0[8, 0, 0] == 1 and x0[9, 7, 7] == 1 and x0[8].sum() == 1 and x0[9].sum() == 1
    assert x1[8, 7, 7] == 1 and x1[9, 0, 0] == 1
    # 2-agent config: slots 3 and 4 are empty, positions and abilities.
    assert not x0[10:12].any() and not x0[22:28].any()


def test_agent_order():
    assert agent_order(env.get_config("ffa"), 2) == [2, 0, 1, 3]
    assert agent_order(env.get_config("team"), 1) == [1, 3, 0, 2]
    assert agent_order(env.get_config("team"), 2) == [2, 0, 1, 3]
    assert agent_order(env.get_config("mini"), 1) == [1, 0]


def test_bomb_and_flame_planes_and_their_scaling():
    agents = (AgentState(0, 0, True, 0, 3, True), AgentState(1, 63, True, 1, 2, False))
    bombs = (Bomb(0, 9, 3, 0, 0), Bomb(8 * 2 + 5, 4, 2, RIGHT, 1))
    s = make_state(BOARD_8, agents=agents, bombs=bombs, flames=(Flame(3 * 8 + 4, 1),))
    x = FeatureEncoder("OneVsOne-v0", 0).encode(observe(s, 0))
    # The bomb under agent 0 counts in the bomb plane though the board shows the agent.
    assert x[3, 0, 0] == 1 and x[3, 2, 5] == 1 and x[3].sum() == 2
    assert x[12, 0, 0] == pytest.approx(0.3) and x[12, 2, 5] == pytest.approx(0.2)
    assert x[13, 0, 0] == pytest.approx(1.0) and x[13, 2, 5] == pytest.approx(4 / 9)
    assert x[14, 0, 0] == 0 and x[14, 2, 5] == pytest.approx(RIGHT / 4)
    assert x[15, 3, 4] == pytest.approx(2 / 3) and x[15].sum() == pytest.approx(2 / 3)
    # Self abilities come from the observation, as constant planes.
    assert np.all(x[16] == 0.0) and np.allclose(x[17], 0.3) and np.all(x[18] == 1.0)
    assert np.allclose(x[19], 0.1) and np.allclose(x[20], 0.2) and np.all(x[21] == 0.0)


def test_dead_agents_have_empty_planes():
    agents = (AgentState(0, 0, True, 1, 2, False), AgentState(1, 63, False, 1, 2, False))
    s = make_state(BOARD_8.replace("1", "."), agents=agents)
    x = FeatureEncoder("OneVsOne-v0", 0).encode(observe(s, 0))
    assert not x[9].any() and not x[19:22].any()


def test_fogged_cells_are_zero_in_every_one_hot_plane():
    s = env.new_game("team", 0)
    obs = observe(s, 0)
    x = FeatureEncoder("team", 0).encode(obs)
    fog = obs["board"] == 5
    assert fog.any()
    assert not x[0:16, fog].any()
    # Agent 0 at (1,1) sees rows/cols 0..5 only; agents 1..3 are in other corners, hidden.
    assert x[8, 1, 1] == 1 and not x[9:12].any()
    # Hidden agents keep their (initial) abilities.
    assert np.allclose(x[19], 0.1) and np.allclose(x[20], 0.2)


def test_bad_inputs_are_refused():
    enc = FeatureEncoder("OneVsOne-v0", 0)
    obs = observe(env.new_game("ffa", 0), 0)
    with pytest.raises(ValueError, match="8x8"):
        enc.encode(obs)
    obs = observe(env.new_game("mini", 0), 0)
    with pytest.raises(ValueError, match="float32"):
        enc.encode(obs, np.zeros((28, 8, 8), dtype=np.float64))
    with pytest.raises(ValueError, match="not an agent"):
        FeatureEncoder("mini", 2)


# -- ability tracking -------------------------------------------------------------------


def _run(s: State, plan, observer: int = 0):
    """Step through a list of joint actions, encoding every observation; returns the
    encoder and the final state."""
    enc = FeatureEncoder(s.config, observer)
    enc.encode(observe(s, observer))
    for acts in plan:
        s = env.step(s, acts).state
        enc.encode(observe(s, observer))
    return enc, s


def test_pick_ups_are_tracked():
    s = make_state("""
    0 . . . . . . .
    . . . . . . . .
    . . . . . . . .
    . . . . . . . .
    . . . . . . . .
    . . . . . . . .
    . . . . . . . .
    . . . . e r k 1
    """)
    enc, s = _run(s, [(STOP, LEFT), (STOP, LEFT), (STOP, LEFT)])
    truth = s.agents[1]
    assert (truth.ammo, truth.blast_strength, truth.can_kick) == (2, 3, True)
    assert (enc.ammo[1], enc.blast_strength[1], enc.can_kick[1]) == (2, 3, True)
    x = enc.encode(observe(s, 0))
    assert np.allclose(x[19], 0.2) and np.allclose(x[20], 0.3) and np.all(x[21] == 1)


def test_bomb_lay_spends_ammo_and_explosion_returns_it():
    agents = (AgentState(0, 0, True, 1, 2, False), AgentState(1, 63, True, 2, 4, False))
    s = make_state(BOARD_8, agents=agents)
    enc = FeatureEncoder(s.config, 0)
    enc.encode(observe(s, 0))
    s = env.step(s, (STOP, LAY_BOMB)).state
    enc.encode(observe(s, 0))
    # Strength learned from the bomb; ammo was assumed 1, so the lay leaves 0.
    assert enc.blast_strength[1] == 4 and enc.ammo[1] == 0
    for _ in range(9):
        s = env.step(s, (STOP, UP)).state
        enc.encode(observe(s, 0))
    assert not s.bombs
    # The observer could not know of the second bomb, so it stays one below the truth.
    assert enc.ammo[1] == 1 and s.agents[1].ammo == 2


def test_kicker_is_recognised():
    agents = (AgentState(0, 0, True, 1, 2, False), AgentState(1, 8 * 5 + 3, True, 1, 2, True))
    s = make_state("""
    0 . . . . . . .
    . . . . . . . .
    . . . . . . . .
    . . . . . . . .
    . . . . . . . .
    . . . 1 b . . .
    . . . . . . . .
    . . . . . . . .
    """, agents=agents, bombs=(Bomb(8 * 5 + 4, 5, 2, 0, 0),))
    enc, s = _run(s, [(STOP, RIGHT)])
    assert s.bombs[0].moving_direction == RIGHT and s.agents[1].position == 8 * 5 + 4
    assert enc.can_kick[1]
    assert enc.ammo[0] == 1  # own bomb: self abilities come from the observation


def test_repeating_an_observation_changes_nothing():
    s = env.new_game("ffa", 4)
    s = env.step(s, (LAY_BOMB, LAY_BOMB, LAY_BOMB, LAY_BOMB)).state
    enc = FeatureEncoder("ffa", 0)
    a = enc.encode(observe(s, 0)).copy()
    b = enc.encode(observe(s, 0))
    np.testing.assert_array_equal(a, b)
    assert enc.ammo == [1, 0, 0, 0]


def _random_game(config: str, seed: int, steps: int):
    rng = np.random.default_rng(seed)
    s = env.new_game(config, seed)
    states = [s]
    for _ in range(steps):
        # Bomb less often than uniform so that games last and power-ups get taken.
        acts = [int(a) if a != LAY_BOMB or rng.random() < 0.2 else STOP
                for a in rng.integers(6, size=len(s.agents))]
        s, _, done, _ = env.step(s, acts)
        states.append(s)
        if done:
            break
    return states


def _unseen_pickups(prev: State, s: State) -> set[int]:
    """Agents that stepped, from ``prev`` to ``s``, onto a cell whose flames died at the
    start of the step revealing a hidden power-up: the item and its pick-up happen within
    one step, so no observation ever shows which power-up it was."""
    return {a.id for a, before in zip(s.agents, prev.agents)
            if a.alive and a.position != before.position and prev.board[a.position] == FLAMES
            and any(cell == a.position for cell, _ in prev.items)}


def _check_tracking(config, seed, observer, steps=150):
    """Every agent's tracked abilities, step by step, against the true ones: equal, except
    for an agent after an unseen pick-up, whose tracked values are then lower bounds (the
    tracker corrects them when the evidence shows: a bomb's strength, one bomb more than the
    tracked ammo, a kick). Returns the states where an unseen pick-up left a gap."""
    enc = FeatureEncoder(config, observer)
    out = np.empty((28, *([env.get_config(config).board_size] * 2)), np.float32)
    unseen: set[int] = set()
    gaps = []
    prev = None
    for s in _random_game(config, seed, steps):
        if prev is not None:
            unseen |= _unseen_pickups(prev, s)
        prev = s
        x = enc.encode(observe(s, observer), out)
        for slot, aid in enumerate(enc.order):
            a = s.agents[aid]
            base = 16 + 3 * slot
            if not a.alive:
                assert not x[base:base + 3].any() and not x[8 + slot].any()
                continue
            assert x[8 + slot].sum() == 1 and x[8 + slot].reshape(-1)[a.position] == 1
            tracked = (round(float(x[base, 0, 0]) * 10), round(float(x[base + 1, 0, 0]) * 10),
                       bool(x[base + 2, 0, 0]))
            true = (a.ammo, a.blast_strength, a.can_kick)
            if aid in unseen and aid != observer:
                assert all(t <= v for t, v in zip(tracked, true)), (aid, s.step_count)
                if tracked != true:
                    gaps.append((s.step_count, aid, tracked, true))
                continue
            assert x[base, 0, 0] == np.float32(a.ammo / 10), (aid, s.step_count)
            assert x[base + 1, 0, 0] == np.float32(a.blast_strength / 10), (aid, s.step_count)
            assert x[base + 2, 0, 0] == float(a.can_kick), (aid, s.step_count)
    return gaps


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), config=st.sampled_from(["ffa", "mini", "OneVsOne-v0"]),
       observer=st.integers(0, 1))
def test_tracking_equals_the_true_abilities_with_full_view(seed, config, observer):
    _check_tracking(config, seed, observer)


def test_a_power_up_revealed_and_taken_in_one_step_is_a_lower_bound_not_a_failure():
    # Issue 8 item 15, the case hypothesis found: OneVsOne-v0, seed 254, observer 1. Agent
    # 0's bomb burns the wood at (5, 0) hiding an extra-bomb (step 28); the flames die at the
    # start of step 31 and agent 0 steps onto the cell in that same step, so the item shows
    # on no board (flames before, the agent after) and its ammo rises unseen from 1 to 2.
    states = _random_game("OneVsOne-v0", 254, 150)
    s30, s31 = states[30], states[31]
    assert s30.step_count == 30 and s30.board[40] == FLAMES and (40, EXTRA_BOMB) in s30.items
    assert s31.agents[0].position == 40 and s31.agents[0].ammo == 2
    assert _unseen_pickups(s30, s31) == {0}
    gaps = _check_tracking("OneVsOne-v0", 254, 1)
    assert gaps[0] == (31, 0, (1, 2, False), (2, 2, False))


@pytest.mark.benchmark
@pytest.mark.parametrize("config", ["mini", "ffa", "team"])
def test_benchmark_encode(config):
    """µs per encode, against `observe` on the same states as the in-run baseline."""
    import time
    states = [s for seed in range(10) for s in _random_game(config, seed, 200)]
    observations = [observe(s, 0) for s in states]
    out = np.empty((28, *([env.get_config(config).board_size] * 2)), np.float32)
    best_enc = best_obs = float("inf")
    for _ in range(5):
        enc = FeatureEncoder(config, 0)
        t = time.perf_counter()
        for o in observations:
            enc.encode(o, out)
        best_enc = min(best_enc, (time.perf_counter() - t) / len(observations))
        t = time.perf_counter()
        for s in states:
            observe(s, 0)
        best_obs = min(best_obs, (time.perf_counter() - t) / len(states))
    print(f"\n{config}: encode {best_enc * 1e6:.1f} us, observe {best_obs * 1e6:.1f} us, "
          f"encode/observe {best_enc / best_obs:.2f} over {len(states)} observations")


def test_encode_state_uses_the_true_abilities_and_leaves_tracking_alone():
    s = env.new_game("ffa", 2)
    s = s.replace(agents=tuple(a._replace(ammo=3, blast_strength=5, can_kick=True)
                               if a.id == 3 else a for a in s.agents))
    enc = FeatureEncoder("ffa", 1)
    x = enc.encode_state(s)
    slot = enc.order.index(3)
    assert np.allclose(x[16 + 3 * slot], 0.3) and np.allclose(x[17 + 3 * slot], 0.5)
    assert np.all(x[18 + 3 * slot] == 1.0)
    assert enc.ammo[3] == 1 and enc.can_kick[3] is False
    tracked = enc.encode(observe(s, 1))
    np.testing.assert_array_equal(x[:16], tracked[:16])
    assert np.allclose(tracked[16 + 3 * slot], 0.1)
