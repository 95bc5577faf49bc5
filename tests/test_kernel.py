"""The compiled step (`env.compiled.kernel`) against the reference `env.rules.step`.

`test_rules_kernel.py` runs every ASCII rule case through the kernel; here whole games are
stepped both ways, in place on one packed vector as the planner does, and every state,
reward, done flag and death attribution must agree."""
from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from env import new_game
from env.agents import make_agent
from env.compiled.kernel import (DEATH_BLAST, DEATH_FLAMES, KernelCapacityError, Workspace, kernel_step,
                        layout, pack, step_inplace, unpack)
from env.observe import observe
from env.replays.replay import load, state_digest
from env.rules import step
from env.state import Bomb, Flame
from test_golden import GOLDENS


class InPlace:
    """One packed vector stepped in place, the way the search uses the kernel."""

    def __init__(self, state):
        self.config = state.config
        self.lay = layout(state.config)
        self.ws = Workspace(state.config)
        self.s = pack(state)

    def step(self, actions):
        done = step_inplace(self.lay.cfg, self.lay.neighbors, self.s,
                            np.asarray(actions, dtype=np.int64), self.ws.ints, self.ws.cells,
                            self.ws.rewards, self.ws.deaths)
        return bool(done), list(self.ws.rewards), self.ws.deaths.copy()

    def state(self):
        return unpack(self.s, self.config)


def _deaths_of(deaths, column, num_agents):
    """The info attribution one column of `Workspace.deaths` encodes."""
    return {i: [o for o in range(num_agents) if int(m) >> o & 1]
            for i, m in enumerate(deaths[:, column]) if m >= 0}


def _check_game(state, choose, max_steps=400):
    """Step ``state`` with both implementations until done; returns steps compared."""
    twin = InPlace(state)
    for t in range(max_steps):
        actions = choose(state)
        ref = step(state, actions)
        done, rewards, deaths = twin.step(actions)
        got = twin.state()
        assert got == ref.state, f"step {ref.state.step_count}: states differ"
        assert (done, rewards) == (ref.done, ref.rewards)
        n = len(state.agents)
        assert _deaths_of(deaths, DEATH_BLAST, n) == ref.info.get("deaths", {})
        assert _deaths_of(deaths, DEATH_FLAMES, n) == ref.info.get("burned_by", {})
        state = ref.state
        if ref.done:
            return t + 1
    return max_steps


def _boost(state, rng):
    """Give every agent kick, ammo and range, so kicks, chains and long rays happen often."""
    agents = tuple(a._replace(can_kick=True, ammo=rng.randint(1, 4),
                              blast_strength=rng.randint(2, 5)) for a in state.agents)
    return state.replace(agents=agents)


def _random_chooser(rng, bomb_weight=2):
    pool = [0, 1, 2, 3, 4] + [5] * bomb_weight
    return lambda state: [rng.choice(pool) for _ in state.agents]


@pytest.mark.parametrize("config", ["mini", "OneVsOne-v0", "ffa", "team"])
def test_random_games_agree_step_by_step(config):
    steps = 0
    for seed in range(25):
        rng = random.Random(seed)
        state = new_game(config, seed)
        if seed % 2:
            state = _boost(state, rng)
        steps += _check_game(state, _random_chooser(rng, bomb_weight=seed % 3))
    assert steps > 500


def test_rule_based_games_agree_step_by_step():
    # Rule-based agents survive long, pick up power-ups and kick: long games with item reveals.
    for config, seed in (("mini", 3), ("ffa", 4), ("team", 5)):
        state = new_game(config, seed)
        agents = [make_agent("rule-based", seed=seed * 10 + i) for i in range(len(state.agents))]
        for i, agent in enumerate(agents):
            agent.init_agent(i, state.config)

        def choose(s):
            return [int(ag.act(observe(s, i))) if s.agents[i].alive else 0
                    for i, ag in enumerate(agents)]
        assert _check_game(state, choose, max_steps=250) > 50


@pytest.mark.parametrize("path", GOLDENS, ids=[p.stem for p in GOLDENS])
def test_golden_replays_match_every_digest_in_place(path):
    rep = load(path)
    twin = InPlace(rep.start())
    for i, joint in enumerate(rep.actions):
        twin.step(joint)
        assert state_digest(twin.state(), rep.version) == rep.digests[i], \
            f"{path.name}: action {i + 1}"


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(config=st.sampled_from(["mini", "ffa", "team"]), seed=st.integers(0, 10_000),
       boost=st.booleans(),
       actions=st.lists(st.integers(0, 5), min_size=40, max_size=240))
def test_any_action_sequence_agrees(config, seed, boost, actions):
    state = new_game(config, seed)
    if boost:
        state = _boost(state, random.Random(seed))
    n = len(state.agents)
    joints = [actions[k:k + n] for k in range(0, len(actions) - n + 1, n)]
    it = iter(joints)
    _check_game(state, lambda s: next(it), max_steps=len(joints))


def test_pack_unpack_round_trip_keeps_order():
    state = new_game("ffa", 7)
    state = state.replace(
        bombs=(Bomb(12, 5, 3, 2, 1), Bomb(30, 9, 2, 0, 0)),
        flames=(Flame(14, 2, 0b101), Flame(14, 0), Flame(50, 1, 0b10)))
    assert unpack(pack(state), state.config) == state


def test_named_offsets_address_each_field():
    """Readers of a packed state (the search, packed observations) address fields by the
    named offsets only: each must land on the field of that name."""
    from env.compiled import kernel as K

    state = new_game("ffa", 7)
    state = state.replace(bombs=(Bomb(12, 5, 3, 2, 1),), flames=(Flame(14, 1, 0b1010),),
                          items=((26, 7),))
    lay = layout(state.config)
    s = pack(state)
    a = state.agents[2]
    assert s[lay.agent(2) + K.AGENT_POSITION] == a.position
    assert s[lay.agent(2) + K.AGENT_ALIVE] == a.alive
    assert s[lay.agent(2) + K.AGENT_AMMO] == a.ammo
    assert s[lay.agent(2) + K.AGENT_BLAST_STRENGTH] == a.blast_strength
    assert s[lay.agent(2) + K.AGENT_CAN_KICK] == a.can_kick
    b = lay.bomb(0)
    assert [s[b + K.BOMB_POSITION], s[b + K.BOMB_LIFE], s[b + K.BOMB_BLAST_STRENGTH],
            s[b + K.BOMB_DIRECTION], s[b + K.BOMB_OWNER]] == [12, 5, 3, 2, 1]
    f = lay.flame(0)
    assert [s[f + K.FLAME_POSITION], s[f + K.FLAME_LIFE], s[f + K.FLAME_OWNERS]] == [14, 1, 10]
    assert [s[lay.item(0) + K.ITEM_CELL], s[lay.item(0) + K.ITEM_CODE]] == [26, 7]
    assert [s[K.H_BOMBS], s[K.H_FLAMES], s[K.H_ITEMS]] == [1, 1, 1]
    assert bytes(s[lay.cfg[K.C_BOARD]:lay.cfg[K.C_BOARD] + 121].astype(np.uint8)) == \
        state.board


def test_pack_refuses_states_the_layout_cannot_hold():
    state = new_game("mini", 1)
    with pytest.raises(KernelCapacityError, match="share a cell"):
        pack(state.replace(bombs=(Bomb(9, 5, 2, 0, 0), Bomb(9, 4, 2, 0, 1))))
    with pytest.raises(KernelCapacityError, match="flame lives"):
        pack(state.replace(flames=(Flame(9, 3),)))


def test_kernel_step_validates_like_the_reference():
    state = new_game("mini", 2)
    with pytest.raises(ValueError, match="expected 2 actions"):
        kernel_step(state, [0])
    with pytest.raises(ValueError, match="not in 0..5"):
        kernel_step(state, [0, 6])


def test_the_input_state_is_untouched():
    state = new_game("mini", 3)
    before = pack(state).copy()
    kernel_step(state, [5, 5])
    assert np.array_equal(pack(state), before)
