"""The stateful wrapper: seeding, the 4-tuple API, act() and render()."""
from __future__ import annotations

import numpy as np
import pytest

import env
from env.adapters.pomme_env import PommermanEnv
from env.agents import Agent, RandomAgent, StaticAgent
from env.ascii import board_to_text
from env.compiled.kernel import unpack
from env.constants import LAY_BOMB, STOP, Result
from env.state import Flame, State


def _play(e: PommermanEnv, seed: int, steps: int = 60) -> list[env.State]:
    e.reset(seed)
    rng = np.random.default_rng(seed)
    states = [e.state]
    for _ in range(steps):
        _, _, done, _ = e.step([int(a) for a in rng.integers(6, size=e.config.num_agents)])
        states.append(e.state)
        if done:
            break
    return states


@pytest.mark.parametrize("config", ["mini", "OneVsOne-v0", "ffa", "team"])
def test_reset_with_a_seed_is_reproducible(config):
    a, b = PommermanEnv(config), PommermanEnv(config)
    assert _play(a, 7) == _play(b, 7)
    assert a.reset(3)[0]["board"].tolist() == b.reset(3)[0]["board"].tolist()
    assert a.reset(3)[0]["board"].tolist() != a.reset(4)[0]["board"].tolist()


def test_reset_without_seed_continues_the_generator():
    a, b = PommermanEnv("mini"), PommermanEnv("mini")
    a.reset(0)
    b.reset(0)
    states_a = []
    states_b = []
    for _ in range(5):
        a.reset()
        b.reset()
        states_a.append(a.state)
        states_b.append(b.state)
    assert states_a == states_b
    assert len({s.board for s in states_a}) == 5


def test_mini_rerandomizes_corners_each_episode():
    e = PommermanEnv("mini")
    e.reset(0)
    starts = set()
    for _ in range(30):
        e.reset()
        starts.add(tuple(a.position for a in e.state.agents))
    n = 8
    corners = {1 * n + 1, 1 * n + n - 2, (n - 2) * n + 1, (n - 2) * n + n - 2}
    assert len(starts) > 4
    assert all(p in corners and q in corners and p != q for p, q in starts)


def test_step_returns_the_old_gym_four_tuple_and_matches_env_step():
    e = PommermanEnv("ffa")
    obs = e.reset(1)
    assert len(obs) == 4 and obs[0]["step_count"] == 0
    before = e.state
    out = e.step([LAY_BOMB, STOP, 1, 2])
    assert isinstance(out, tuple) and len(out) == 4
    obs, rewards, done, info = out
    expected = env.step(before, [LAY_BOMB, STOP, 1, 2])
    assert e.state == expected.state and rewards == expected.rewards and done is False
    assert info == {"result": Result.Incomplete}
    assert obs[0]["step_count"] == 1 and obs[0]["ammo"] == 0


def test_bad_actions_and_misuse_are_refused():
    e = PommermanEnv("mini")
    with pytest.raises(RuntimeError, match="reset"):
        e.step([0, 0])
    e.reset(0)
    with pytest.raises(ValueError, match="expected 2 actions"):
        e.step([0])
    with pytest.raises(ValueError, match="0..5"):
        e.step([0, 6])
    with pytest.raises(RuntimeError, match="agents"):
        e.act(e.observations())
    with pytest.raises(ValueError, match="has 2 agents"):
        PommermanEnv("mini", [StaticAgent()])


class _Recorder(Agent):
    """Records what it is given; lays a bomb first, then stands still."""

    def __init__(self, wants_state: bool) -> None:
        super().__init__(0)
        self.wants_state = wants_state
        self.calls: list[tuple[dict, State | None]] = []
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def act(self, observation, state=None) -> int:
        self.calls.append((observation, state))
        return LAY_BOMB if len(self.calls) == 1 else STOP


def test_act_asks_living_agents_and_passes_state_to_planners():
    planner, plain = _Recorder(True), _Recorder(False)
    e = PommermanEnv("OneVsOne-v0", [planner, plain])
    assert planner.agent_id == 0 and plain.agent_id == 1 and plain.config.name == "OneVsOne-v0"
    obs = e.reset(2)
    assert planner.resets == 1 and plain.resets == 1
    assert e.act(obs) == [LAY_BOMB, LAY_BOMB]
    assert planner.calls[0][1] is e.state and plain.calls[0][1] is None
    assert planner.calls[0][0]["position"] == obs[0]["position"]


def test_dead_agents_get_stop_without_being_asked():
    planner, plain = _Recorder(True), _Recorder(False)
    e = PommermanEnv("OneVsOne-v0", [planner, plain])
    e.reset(0)
    s = e.state
    e._state = s.replace(agents=(s.agents[0], s.agents[1]._replace(alive=False)))
    assert e.act(e.observations()) == [LAY_BOMB, STOP]
    assert not plain.calls


def test_training_agent_death_ends_the_episode():
    # A 4-agent FFA game: agent 0 dies in its own blast while the three others live on.
    e = PommermanEnv("ffa", training_agent=0)
    e.reset(0)
    done = False
    steps = 0
    e.step([LAY_BOMB, STOP, STOP, STOP])
    while not done:
        _, rewards, done, info = e.step([STOP] * 4)
        steps += 1
    assert steps == 9 and not e.state.agents[0].alive
    assert info["deaths"] == {0: [0]} and rewards[0] == -1
    assert sum(a.alive for a in e.state.agents) == 3
    # Without a training agent the same game goes on.
    f = PommermanEnv("ffa")
    f.reset(0)
    f.step([LAY_BOMB, STOP, STOP, STOP])
    for _ in range(9):
        _, _, done, _ = f.step([STOP] * 4)
    assert not done
    with pytest.raises(RuntimeError, match="over"):
        e.step([STOP] * 4)


def test_render_is_the_ascii_board_and_agent_lines():
    e = PommermanEnv("mini")
    e.reset(5)
    text = e.render()
    lines = text.splitlines()
    assert lines[0] == "mini  step 0/800"
    assert "\n".join(lines[1:9]) == board_to_text(e.state.board, 8)
    assert lines[9].startswith("agent 0 (") and "ammo 1 strength 2 kick no" in lines[9]


def test_full_episodes_with_random_agents_end():
    e = PommermanEnv("mini", [RandomAgent(1), RandomAgent(2)])
    for seed in range(3):
        rewards, info = e.run_episode(seed)
        assert info["result"] in (Result.Win, Result.Tie)
        assert len(rewards) == 2


def _same_observations(got, want):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert list(g) == list(w)
        for key in w:
            a, b = g[key], w[key]
            assert type(a) is type(b), (key, type(a), type(b))
            if isinstance(b, np.ndarray):
                assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), key
            elif isinstance(b, tuple):
                assert [type(x) for x in a] == [type(x) for x in b] and a == b, key
            else:
                assert a == b, key


@pytest.mark.parametrize("config", ["mini", "OneVsOne-v0", "ffa", "team"])
@pytest.mark.parametrize("training_agent", [None, 1])
def test_the_kernel_engine_is_the_reference_engine_step_by_step(config, training_agent):
    # Same seeds and actions through both engines: identical observations (keys, types,
    # dtypes, values; fog included), rewards, done, info (deaths included) and states,
    # across resets.
    fast = PommermanEnv(config, training_agent=training_agent)
    ref = PommermanEnv(config, training_agent=training_agent, engine="reference")
    assert fast.engine == "kernel"
    rng = np.random.default_rng(0)
    steps = 0
    for episode in range(12):
        _same_observations(fast.reset(episode), ref.reset(episode))
        done = False
        while not done:
            weights = np.array([1, 1, 1, 1, 1, 1 + episode % 3], float)
            actions = [int(a) for a in rng.choice(6, size=fast.config.num_agents,
                                                  p=weights / weights.sum())]
            got, want = fast.step(actions), ref.step(actions)
            _same_observations(got[0], want[0])
            assert got[1:] == want[1:] and type(got[1][0]) is type(want[1][0])
            assert fast.state == ref.state
            done = got[2]
            steps += 1
    assert steps > 100


def test_observations_are_fresh_arrays_every_step():
    e = PommermanEnv("mini")
    first = e.reset(1)
    board = first[0]["board"].copy()
    e.step([LAY_BOMB, STOP])
    assert np.array_equal(first[0]["board"], board)


def test_unknown_engine_and_step_before_reset_are_refused():
    with pytest.raises(ValueError, match="engine"):
        PommermanEnv("mini", engine="fast")
    with pytest.raises(RuntimeError, match="reset"):
        PommermanEnv("mini").step([0, 0])


class _Scorer(Agent):
    """Stops, and keeps the final rewards it is told."""

    def __init__(self, seed=None):
        super().__init__(seed)
        self.finals: list[int] = []

    def act(self, observation, state=None) -> int:
        return STOP

    def episode_end(self, reward: int) -> None:
        self.finals.append(reward)


@pytest.mark.parametrize("engine", ["kernel", "reference"])
def test_episode_end_reaches_the_agents_on_both_engines(engine):
    agents = [_Scorer(), _Scorer()]
    e = PommermanEnv("mini", agents=agents, engine=engine)
    e.reset(0)
    e.step([LAY_BOMB, STOP])
    done = False
    while not done:  # agent 0 stands on its own bomb: dead at step 10, agent 1 wins
        _, rewards, done, info = e.step(e.act(e.observations()))
    assert [a.finals for a in agents] == [[-1], [1]]
    assert info["result"] == Result.Win and info["winners"] == [1]


@pytest.mark.parametrize("engine", ["kernel", "reference"])
def test_start_advance_and_the_read_accessors_agree_with_step(engine):
    # `start` at a drawn board, then `advance` (no observations) and `step` side by side.
    e, f = PommermanEnv("ffa", engine=engine), PommermanEnv("ffa", engine=engine)
    board = env.new_game(env.get_config("ffa"), np.random.default_rng(5))
    assert e.start(board)[2]["board"].tolist() == f.start(board)[2]["board"].tolist()
    rng = np.random.default_rng(0)
    for _ in range(80):
        actions = [int(a) for a in rng.integers(6, size=4)]
        rewards, done, info = e.advance(actions)
        _, f_rewards, f_done, f_info = f.step(actions)
        assert (rewards, done, info) == (f_rewards, f_done, f_info)
        assert e.state == f.state and e.step_count == e.state.step_count
        assert e.alive_ids() == e.state.alive_ids()
        if done:
            break
    with pytest.raises(ValueError, match="config"):
        e.start(env.new_game(env.get_config("mini"), np.random.default_rng(0)))


def test_the_packed_state_is_the_live_position_and_kernel_only():
    e = PommermanEnv("mini")
    e.reset(0)
    e.step([LAY_BOMB, STOP])
    assert unpack(e.packed.copy(), e.config) == e.state
    with pytest.raises(RuntimeError, match="kernel"):
        PommermanEnv("mini", engine="reference").packed


def test_a_state_the_kernel_cannot_hold_is_refused_and_changes_nothing():
    e = PommermanEnv("mini")
    e.reset(0)
    before = e.state
    bad = before.replace(flames=(Flame(9, 7),))  # a flame life the kernel has no room for
    with pytest.raises(ValueError, match="flame lives"):
        e.start(bad)
    assert e.state == before and unpack(e.packed.copy(), e.config) == before


def test_every_env_refuses_an_unknown_engine_naming_the_engines():
    pytest.importorskip("gymnasium")
    pytest.importorskip("pettingzoo")
    from env.adapters.gym import PommermanGymEnv
    from env.adapters.pettingzoo import PommermanParallelEnv

    for make in (lambda: PommermanEnv("mini", engine="numba"),
                 lambda: PommermanGymEnv("mini", engine="numba"),
                 lambda: PommermanParallelEnv("mini", engine="numba")):
        with pytest.raises(ValueError, match=r"engine must be one of \('kernel', 'reference'\), "
                                             r"got 'numba'"):
            make()
