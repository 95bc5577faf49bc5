"""Planes from the packed state (`env.compiled.kernel_obs`) against the references: `observe` then
`FeatureEncoder.encode`, tracking included, on every state of real games of every config
(fog in ``team``), for every observer, across episode boundaries."""
from __future__ import annotations

import random

import numpy as np
import pytest

from env import new_game
from env.agents import make_agent
from env.features import FeatureEncoder
from env.compiled.kernel import pack
from env.compiled.kernel_obs import PlaneEncoder
from env.observe import observe
from env.rules import step


def _games(config, seeds, chooser):
    """(observer encoders, states) of whole games: yields each state in order."""
    for seed in seeds:
        rng = random.Random(seed)
        state = new_game(config, seed)
        agents = None
        if chooser == "rule-based":
            agents = [make_agent("rule-based", seed=seed * 10 + i)
                      for i in range(len(state.agents))]
            for i, a in enumerate(agents):
                a.init_agent(i, state.config)
        yield None  # a new episode
        while True:
            yield state
            if agents is None:
                weights = [1, 1, 1, 1, 1, 1 + seed % 4]
                actions = [rng.choices(range(6), weights)[0] for _ in state.agents]
            else:
                actions = [agents[a.id].act(observe(state, a.id), state) if a.alive else 0
                           for a in state.agents]
            result = step(state, actions)
            state = result.state
            if result.done:
                yield state
                break


@pytest.mark.parametrize("config, seeds, chooser", [
    ("mini", range(30), "random"),
    ("OneVsOne-v0", range(30), "random"),
    ("ffa", range(12), "random"),
    ("team", range(12), "random"),
    ("ffa", range(3), "rule-based"),
    ("team", range(3), "rule-based"),
])
def test_planes_equal_observe_then_encode(config, seeds, chooser):
    refs = fast = None
    states = 0
    for state in _games(config, seeds, chooser):
        if state is None:
            refs = fast = None
            continue
        if refs is None:
            k = len(state.agents)
            refs = [FeatureEncoder(state.config, i) for i in range(k)]
            fast = [PlaneEncoder(state.config, i) for i in range(k)]
        s = pack(state)
        n = state.config.board_size
        for ref, mine in zip(refs, fast):
            want = ref.encode(observe(state, ref.agent_id))
            got = mine.encode(s, np.full((28, n, n), np.nan, dtype=np.float32))
            assert np.array_equal(got, want), (config, state.step_count, ref.agent_id,
                                               np.argwhere(got != want)[:5])
            assert mine.abilities() == (ref.ammo, ref.blast_strength, ref.can_kick)
        states += 1
    assert states > 200


def test_reset_starts_over_as_another_agent_and_a_repeat_is_harmless():
    state = new_game("mini", 4)
    rng = random.Random(4)
    ref, mine = FeatureEncoder(state.config, 0), PlaneEncoder(state.config, 0)
    out = np.zeros((28, 8, 8), np.float32)
    for episode in range(3):
        me = episode % 2
        ref = FeatureEncoder(state.config, me)
        mine.reset(me)
        state = new_game("mini", 100 + episode)
        for _ in range(40):
            for _ in range(2):  # a repeated observation changes nothing
                np.testing.assert_array_equal(mine.encode(pack(state), out),
                                              ref.encode(observe(state, me)))
            result = step(state, [rng.choice([0, 1, 2, 3, 4, 5, 5]) for _ in state.agents])
            if result.done:
                break
            state = result.state
    with pytest.raises(ValueError, match="not an agent"):
        mine.reset(2)
