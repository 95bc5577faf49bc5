"""The PettingZoo ParallelEnv (``[pettingzoo]`` extra): PettingZoo's API and seed tests for
every config and observation form, dead agents removed, truncation at the step limit."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("pettingzoo")

from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

from env.constants import LAY_BOMB, STOP  # noqa: E402
from env.features import FeatureEncoder  # noqa: E402
from env.observe import observe  # noqa: E402
from env.adapters.pettingzoo import PommermanParallelEnv, env, parallel_env  # noqa: E402
from tests.equality import same  # noqa: E402


def test_constructible_with_no_arguments():
    e = PommermanParallelEnv()
    assert e.config.name == "mini" and e.possible_agents == ["agent_0", "agent_1"]
    obs, infos = e.reset(seed=0)
    assert set(obs) == set(infos) == {"agent_0", "agent_1"}
    assert obs["agent_1"].shape == (28, 8, 8)
    assert parallel_env(config="ffa").possible_agents[3] == "agent_3"


@pytest.mark.parametrize("observation", ["planes", "dict"])
@pytest.mark.parametrize("config", ["mini", "OneVsOne-v0", "ffa", "team"])
def test_pettingzoos_api_and_seed_tests_pass(config, observation):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(PommermanParallelEnv(config, observation=observation),
                          num_cycles=1000)
        parallel_seed_test(lambda: PommermanParallelEnv(config, observation=observation))
    assert [str(w.message) for w in caught] == []


def test_a_dead_agent_is_terminated_and_removed():
    e = PommermanParallelEnv("ffa")
    e.reset(seed=3)
    actions = {a: STOP for a in e.agents}
    _, rewards, terms, truncs, _ = e.step({**actions, "agent_2": LAY_BOMB})
    for _ in range(9):
        obs, rewards, terms, truncs, infos = e.step({a: STOP for a in e.agents})
    assert terms == {"agent_0": False, "agent_1": False, "agent_2": True, "agent_3": False}
    assert rewards["agent_2"] == -1.0 and rewards["agent_0"] == 0.0
    assert e.agents == ["agent_0", "agent_1", "agent_3"]
    obs, rewards, terms, truncs, infos = e.step({a: STOP for a in e.agents})
    assert set(obs) == {"agent_0", "agent_1", "agent_3"}
    with pytest.raises(ValueError, match="not in the game"):
        e.step({"agent_2": STOP})


def test_with_team_credit_a_dead_agent_waits_for_its_teams_result():
    # team_credit: agent_0 dies by its own bomb while agent_2 lives; it stays in the game
    # (its actions taken as Stop) and ends with its team's reward, as the playground's dead
    # players do. Without it the same game removes agent_0 at its death with 0.
    ends = {}
    for credit in (False, True):
        e = PommermanParallelEnv("team", max_steps=30, team_credit=credit)
        e.reset(seed=3)
        e.step({"agent_0": LAY_BOMB})
        seen_dead = False
        while e.agents:
            acting = list(e.agents)
            before = e.game_state
            dead_bombs = {"agent_0": LAY_BOMB} if seen_dead and "agent_0" in acting else {}
            _, rewards, terms, truncs, infos = e.step(dead_bombs)
            if not before.agents[0].alive and "agent_0" in acting:
                # A waiting dead agent's bomb was not laid: Stop in its place.
                assert e.game_state.agents[0].position == before.agents[0].position
                assert e.game_state.agents[0].ammo == before.agents[0].ammo
            if "agent_0" in rewards:
                ends["agent_0", credit] = (rewards["agent_0"], terms["agent_0"],
                                           truncs["agent_0"], e.game_state.step_count)
            seen_dead = seen_dead or not e.game_state.agents[0].alive
        assert seen_dead
    reward, term, trunc, at = ends["agent_0", False]
    assert reward == 0.0 and term and not trunc and at < 30  # removed at its death
    reward, term, trunc, at = ends["agent_0", True]
    assert at == 30 and trunc and not term and reward == -1.0  # the tie of its team, at 30
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(PommermanParallelEnv("team", team_credit=True), num_cycles=1000)
    assert [str(w.message) for w in caught] == []


def test_the_game_end_terminates_or_truncates_everyone():
    e = PommermanParallelEnv("OneVsOne-v0")
    e.reset(seed=1)
    e.step({"agent_0": LAY_BOMB, "agent_1": STOP})
    while e.agents:
        _, rewards, terms, truncs, infos = e.step({a: STOP for a in e.agents})
    assert rewards == {"agent_0": -1.0, "agent_1": 1.0}
    assert terms == {"agent_0": True, "agent_1": True} and not any(truncs.values())
    assert infos["agent_1"] == {"result": "Win", "winners": ["agent_1"]}
    short = PommermanParallelEnv("team", max_steps=4)
    short.reset(seed=0)
    for _ in range(4):
        _, rewards, terms, truncs, infos = short.step({a: STOP for a in short.agents})
    assert all(truncs.values()) and not any(terms.values()) and short.agents == []
    assert set(rewards.values()) == {-1.0} and infos["agent_0"]["result"] == "Tie"
    with pytest.raises(RuntimeError, match="reset"):
        short.step({})


def test_observations_are_each_agents_own():
    e = PommermanParallelEnv("team", observation="dict")
    obs, _ = e.reset(seed=4)
    for i, name in enumerate(e.possible_agents):
        raw = observe(e.game_state, i)
        assert np.array_equal(obs[name]["board"], raw["board"])
        assert e.observation_space(name).contains(obs[name])
    planes = PommermanParallelEnv("ffa")
    obs, _ = planes.reset(seed=4)
    want = FeatureEncoder(planes.config, 3).encode(observe(planes.game_state, 3))
    assert np.array_equal(obs["agent_3"], want)


def test_seeding_and_render():
    a, b = PommermanParallelEnv(render_mode="rgb_array"), PommermanParallelEnv()
    a.reset(seed=7)
    b.reset(seed=7)
    assert a.game_state == b.game_state
    first = a.game_state
    a.reset()
    assert a.game_state != first
    assert a.render().shape == (128, 128, 3)
    assert PommermanParallelEnv().render() is None


@pytest.mark.parametrize("config", ["mini", "ffa", "team"])
def test_pettingzoos_state_and_aec_api_tests_pass(config):
    from pettingzoo.test import api_test
    from pettingzoo.test.state_test import state_test

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        api_test(env(config=config), num_cycles=300)
        state_test(env(config=config), parallel_env(config=config), num_cycles=300)
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("config", ["mini", "ffa", "team"])
def test_the_global_state_is_the_whole_game_seen_by_no_one(config):
    e = parallel_env(config=config)
    n = e.config.board_size
    seen_bombs = seen_flames = 0
    for seed in range(4, 8):  # a few games, so that bombs and flames are among the states
        e.reset(seed=seed)
        for i, agent in enumerate(e.possible_agents):  # the same games on every run
            e.action_space(agent).seed(seed * 10 + i)
        while e.agents:
            _check_global_state(e, n)
            state = e.game_state
            seen_bombs += bool(state.bombs)
            seen_flames += bool(state.flames)
            e.step({a: (LAY_BOMB if np.random.default_rng(state.step_count).random() < 0.2
                        else e.action_space(a).sample()) for a in e.agents})
    assert seen_bombs and seen_flames
    # Team games: the state is not any agent's fogged view.
    if config == "team":
        e.reset(seed=0)
        assert (e.state()[0:8].sum(0) > 0).sum() > (
            FeatureEncoder(e.config, 0).encode(observe(e.game_state, 0))[0:8].sum(0) > 0).sum()


def _check_global_state(e, n: int) -> None:
    s = e.state()
    assert e.state_space.contains(s) and s.shape == (28, n, n)
    state = e.game_state
    board = np.frombuffer(state.board, np.uint8).reshape(n, n)
    # No fog: every cell is in exactly one board plane or is an agent's (plane 3 marks
    # bombs, under agents too).
    others = s[[0, 1, 2, 4, 5, 6, 7]].sum(0)
    assert np.array_equal(others + (board == 3) + (board >= 10), np.ones((n, n)))
    assert sorted(np.flatnonzero(s[3])) == sorted({b.position for b in state.bombs})
    for a in state.agents:  # planes 8-11 and 16-27 by agent id, true abilities
        assert s[8 + a.id].sum() == a.alive
        if a.alive:
            assert s[8 + a.id].reshape(-1)[a.position] == 1
            assert s[16 + 3 * a.id, 0, 0] == np.float32(a.ammo / 10)
            assert s[17 + 3 * a.id, 0, 0] == np.float32(a.blast_strength / 10)
            assert s[18 + 3 * a.id, 0, 0] == float(a.can_kick)
    if e.config.view_size is None and state.agents[0].alive:
        # With a full view, agent 0's own planes of the same position (its order is 0, 1,
        # 2, 3 outside team games), given the true abilities, are the state.
        assert np.array_equal(s, FeatureEncoder(e.config, 0).encode_state(state))


def test_the_aec_factory_plays_a_game_in_turns():
    aec = env(config="mini")
    aec.reset(seed=1)
    turns = []
    for agent in aec.agent_iter(max_iter=4000):
        obs, reward, termination, truncation, info = aec.last()
        turns.append(agent)
        aec.step(None if termination or truncation else STOP if len(turns) > 2 else LAY_BOMB)
    assert turns[:4] == ["agent_0", "agent_1", "agent_0", "agent_1"]
    assert not aec.agents


@pytest.mark.parametrize("observation", ["planes", "dict"])
@pytest.mark.parametrize("config, team_credit", [
    ("mini", False), ("OneVsOne-v0", False), ("ffa", False), ("team", False), ("team", True)])
def test_the_kernel_engine_plays_the_reference_engines_games(config, team_credit,
                                                               observation):
    # The same seeds and actions: the same five dicts step for step, and the same positions.
    fast = PommermanParallelEnv(config, observation=observation, team_credit=team_credit)
    slow = PommermanParallelEnv(config, observation=observation, team_credit=team_credit,
                                engine="reference")
    rng = np.random.default_rng(2)
    steps = 0
    for game in range(8):
        assert same(fast.reset(seed=20 + game), slow.reset(seed=20 + game))
        while fast.agents:
            assert fast.agents == slow.agents
            actions = {a: int(rng.choice(6, p=[0.35, 0.15, 0.15, 0.15, 0.15, 0.05]))
                       for a in fast.agents}
            assert same(fast.step(actions), slow.step(actions)), (game, steps)
            steps += 1
        assert not slow.agents and fast.game_state == slow.game_state
        assert np.array_equal(fast.state(), slow.state())
    assert steps > 100


def test_an_unknown_engine_is_refused():
    with pytest.raises(ValueError, match="engine"):
        PommermanParallelEnv("mini", engine="fast")
