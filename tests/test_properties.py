"""Invariants of the step, checked by hypothesis over random games of every config.

Each example plays a fresh board (config and seed drawn by hypothesis) under seeded random
joint actions and checks every step of the game. The generator is re-seeded for every
example, so a failure is reproduced by the example hypothesis prints.
"""
from __future__ import annotations

import copy
from typing import Iterator

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import env
from env.constants import AGENT0, BOMB, DEFAULT_BOMB_LIFE, EXTRA_BOMB, FLAMES, LAY_BOMB, MAX_AMMO, \
    NEW_FLAME_LIFE, PASSAGE, POWERUPS, WOOD
from env.state import State, is_consistent, state_from_dict, state_to_dict

CONFIG_NAMES = ["mini", "OneVsOne-v0", "ffa", "team"]
SETTINGS = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _reveal_items(state: State) -> State:
    """The same board with every hidden power-up already uncovered, so that random play
    picks up items (otherwise wood must burn first, and random agents rarely live that long)."""
    board = bytearray(state.board)
    for cell, code in state.items:
        board[cell] = code
    return state.replace(board=bytes(board), items=())


@st.composite
def games(draw) -> tuple[State, np.random.Generator, int, float]:
    """A fresh board of any config (sometimes with power-ups uncovered, sometimes with every
    agent able to kick: kicks are where the conflict rules are most intricate), plus a
    seeded generator of joint actions, a number of steps and the chance of a Bomb action."""
    name = draw(st.sampled_from(CONFIG_NAMES))
    state = env.new_game(name, draw(st.integers(0, 2**31 - 1)))
    if draw(st.booleans()):
        state = _reveal_items(state)
    if draw(st.booleans()):
        state = state.replace(agents=tuple(a._replace(can_kick=True) for a in state.agents))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    return state, rng, draw(st.integers(40, 150)), draw(st.sampled_from([0.05, 0.15, 0.3]))


def play(state: State, rng: np.random.Generator, steps: int,
         p_bomb: float) -> Iterator[tuple[State, list[int], env.StepResult]]:
    """``(state, actions, result)`` for each step of random play until ``steps`` are done or
    the game ends."""
    p = np.full(6, (1.0 - p_bomb) / 5)
    p[LAY_BOMB] = p_bomb
    for _ in range(steps):
        actions = [int(a) for a in rng.choice(6, size=len(state.agents), p=p)]
        result = env.step(state, actions)
        yield state, actions, result
        if result.done:
            return
        state = result.state


def snapshot(state: State) -> tuple:
    return (state.config, state.step_count, state.board, state.agents, state.bombs,
            state.flames, state.items, state_to_dict(state))


@SETTINGS
@given(games())
def test_step_never_mutates_its_input(game):
    for state, actions, _ in play(*game):
        before, acts = snapshot(state), list(actions)
        env.step(state, actions)
        assert snapshot(state) == before
        assert actions == acts


@SETTINGS
@given(games())
def test_clones_are_independent(game):
    for state, actions, result in play(*game):
        before = snapshot(state)
        clone = state.clone()
        assert clone == state and clone is not state
        stepped = env.step(clone, actions)
        assert stepped.state == result.state
        clone.board = bytes(len(state.board))
        clone.agents = ()
        changed = clone.replace(step_count=state.step_count + 5, bombs=())
        assert changed.step_count == state.step_count + 5
        assert snapshot(state) == before


@SETTINGS
@given(games())
def test_the_same_state_and_actions_give_the_same_result(game):
    for state, actions, result in play(*game):
        for twin in (state, copy.deepcopy(state), state_from_dict(state_to_dict(state))):
            again = env.step(twin, list(actions))
            assert again.state == result.state
            assert (again.rewards, again.done, again.info) == (result.rewards, result.done,
                                                               result.info)


def board_problems(state: State) -> list[str]:
    """Every way the board can disagree with the agent, bomb, flame and item lists (written
    independently of `is_consistent`)."""
    n = state.config.board_size
    board = state.board
    alive = {a.position: a.id for a in state.agents if a.alive}
    bombs = [b.position for b in state.bombs]
    flames = {f.position for f in state.flames}
    problems = []
    if len(alive) != len([a for a in state.agents if a.alive]):
        problems.append("two living agents share a cell")
    if len(set(bombs)) != len(bombs):
        problems.append("two bombs share a cell")
    for cell in range(n * n):
        code = board[cell]
        if cell in alive:
            want = {AGENT0 + alive[cell]}
        elif cell in flames:
            want = {FLAMES}
        elif cell in bombs:
            want = {BOMB}
        else:
            want = set(range(AGENT0)) - {BOMB, FLAMES, 5, 9}  # fog and dummy never on a board
        if code not in want:
            problems.append(f"cell {divmod(cell, n)} shows {code}, lists say {sorted(want)}")
    for cell in flames & set(alive):
        problems.append(f"living agent on flames at {divmod(cell, n)}")
    for cell in flames & set(bombs):
        problems.append(f"bomb left on flames at {divmod(cell, n)}")
    for cell, code in state.items:
        if code not in POWERUPS or board[cell] not in (WOOD, FLAMES):
            problems.append(f"hidden item {code} at {divmod(cell, n)} over {board[cell]}")
    for b in state.bombs:
        if not 1 <= b.life <= DEFAULT_BOMB_LIFE or not 0 <= b.moving_direction <= 4:
            problems.append(f"bomb {b}")
    for f in state.flames:
        if not 0 <= f.life <= NEW_FLAME_LIFE:
            problems.append(f"flame {f}")
    return problems


@SETTINGS
@given(games())
def test_board_codes_agree_with_the_lists(game):
    state = game[0]
    assert board_problems(state) == [] and is_consistent(state) == []
    for _, _, result in play(*game):
        assert board_problems(result.state) == []
        assert is_consistent(result.state) == []


def code_after_flames_age(state: State, cell: int) -> int:
    """What the cell shows once the step's first phase has aged the flames (before anyone
    moves): a cell whose flames all die shows the hidden item, taken by the first of them to
    die, else passage; a cell with a surviving flame is still flames."""
    here = [f.life for f in state.flames if f.position == cell]
    if not here:
        return state.board[cell]
    if any(life > 0 for life in here):
        return FLAMES
    return dict(state.items).get(cell, PASSAGE)


@SETTINGS
@given(games())
def test_ammo_plus_live_bombs_is_the_bomb_capacity(game):
    # Capacity = 1 + ExtraBomb pick-ups, at most 10. Laying, exploding (returned even to a dead
    # owner) and picking up all keep ammo + own live bombs equal to it, so equality is exact.
    state = game[0]
    capacity = {a.id: 1 for a in state.agents}
    for state, _, result in play(*game):
        new = result.state
        for before, after in zip(state.agents, new.agents):
            if (before.alive and after.position != before.position
                    and code_after_flames_age(state, after.position) == EXTRA_BOMB):
                capacity[after.id] = min(capacity[after.id] + 1, MAX_AMMO)
        for a in new.agents:
            live = sum(1 for b in new.bombs if b.owner == a.id)
            assert a.ammo + live == capacity[a.id], (a, live, capacity)
            assert 0 <= a.ammo <= MAX_AMMO


@SETTINGS
@given(games())
def test_steps_count_and_dead_agents_stay_dead(game):
    for state, _, result in play(*game):
        new = result.state
        assert new.step_count == state.step_count + 1
        for before, after in zip(state.agents, new.agents):
            assert after.id == before.id
            if not before.alive:
                assert after == before._replace(ammo=after.ammo)
        died = {a.id for a, b in zip(state.agents, new.agents) if a.alive and not b.alive}
        assert set(result.info.get("deaths", {})) == died
