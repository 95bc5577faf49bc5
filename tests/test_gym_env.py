"""The Gymnasium environment (``[gym]`` extra): Gymnasium's own checker with no warnings,
seeding, terminated vs truncated, the two observation forms, rendering, opponents."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import env.adapters.gym as env_gym  # noqa: E402
from boards import make_state, small_config  # noqa: E402
from env.constants import DOWN, LAY_BOMB, RIGHT, STOP, GameType  # noqa: E402
from env.features import FeatureEncoder  # noqa: E402
from env.observe import observe  # noqa: E402
from env.replays.render import render_rgb  # noqa: E402
from tests.equality import same  # noqa: E402


@pytest.mark.parametrize("observation", ["planes", "dict"])
@pytest.mark.parametrize("config", ["mini", "OneVsOne-v0", "ffa", "team"])
def test_gymnasiums_checker_passes_without_warnings(config, observation):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        e = gymnasium.make(env_gym.ENV_ID, config=config, observation=observation,
                           opponent="random")
        check_env(e.unwrapped)
    assert [str(w.message) for w in caught] == []


def test_reset_seed_fixes_the_episode():
    def run(seed):
        e = env_gym.PommermanGymEnv("mini", opponent="random")
        obs, _ = e.reset(seed=seed)
        frames, rewards = [obs], []
        e.action_space.seed(0)
        for _ in range(40):
            obs, r, term, trunc, _ = e.step(e.action_space.sample())
            frames.append(obs)
            rewards.append(r)
            if term or trunc:
                break
        return frames, rewards

    a, b, c = run(3), run(3), run(4)
    assert len(a[0]) == len(b[0]) and all(np.array_equal(x, y) for x, y in zip(a[0], b[0]))
    assert a[1] == b[1]
    assert not np.array_equal(a[0][0], c[0][0])


def test_the_step_limit_truncates():
    e = env_gym.PommermanGymEnv("mini", opponent="static", max_steps=5)
    e.reset(seed=0)
    for t in range(1, 6):
        _, reward, terminated, truncated, info = e.step(STOP)
        assert not terminated and truncated == (t == 5)
    assert reward == -1.0 and info["result"] == "Tie" and info["step_count"] == 5
    with pytest.raises(RuntimeError, match="reset"):
        e.step(STOP)


def test_dying_terminates_with_the_loss():
    e = env_gym.PommermanGymEnv("OneVsOne-v0", opponent="static")
    e.reset(seed=1)
    _, reward, terminated, truncated, _ = e.step(LAY_BOMB)
    steps = 1
    while not terminated and not truncated:
        _, reward, terminated, truncated, info = e.step(STOP)
        steps += 1
    assert (steps, reward, terminated, truncated) == (10, -1.0, True, False)
    assert info["result"] == "Win" and info["winners"] == [1]


def test_the_learners_outcome_when_it_bombs_itself_in_one_vs_one():
    # The game's result says "Win" (the opponent's); the learner's outcome says loss.
    e = env_gym.PommermanGymEnv("OneVsOne-v0", opponent="static")
    _, info = e.reset(seed=1)
    assert "outcome" not in info
    _, _, terminated, _, info = e.step(LAY_BOMB)
    while not terminated:
        _, _, terminated, _, info = e.step(STOP)
        if not terminated:
            assert "outcome" not in info
    assert info["result"] == "Win" and info["winners"] == [1]
    assert (info["outcome"], info["suicide"]) == ("loss", True)
    assert (info["episode_return"], info["episode_length"]) == (-1.0, 10)


def test_an_ffa_death_is_a_loss_while_the_game_goes_on():
    e = env_gym.PommermanGymEnv("ffa", opponent="static")
    e.reset(seed=1)
    _, _, terminated, _, info = e.step(LAY_BOMB)
    while not terminated:
        _, _, terminated, _, info = e.step(STOP)
    assert info["result"] == "Incomplete" and "winners" not in info
    assert (info["outcome"], info["suicide"], info["episode_return"]) == ("loss", True, -1.0)


def test_a_win_by_the_learners_bomb():
    # The learner (0) lays a bomb beside the static opponent (1) and walks out of its cross.
    e = env_gym.PommermanGymEnv(small_config(5, 2, GameType.OneVsOne), opponent="static")
    e.reset(seed=0)
    e.state = make_state("""
        0 1 + + +
        . + + + +
        . . + + +
        + + + + +
        + + + + +
    """, config=e.config)
    moves = [LAY_BOMB, DOWN, DOWN, RIGHT] + [STOP] * 9
    for t, action in enumerate(moves):
        _, reward, terminated, truncated, info = e.step(action)
        if terminated:
            break
    assert terminated and not truncated and reward == 1.0 and t == 9
    assert (info["result"], info["winners"]) == ("Win", [0])
    assert (info["outcome"], info["suicide"]) == ("win", False)
    assert (info["episode_return"], info["episode_length"]) == (1.0, 10)


def test_the_step_limit_is_a_tie_and_monitor_wrappers_read_the_stats():
    from gymnasium.wrappers import RecordEpisodeStatistics

    # Gymnasium's episode recorder refuses an "episode" key it did not write: none here.
    e = RecordEpisodeStatistics(env_gym.PommermanGymEnv("mini", opponent="static",
                                                        max_steps=7))
    e.reset(seed=0)
    for _ in range(7):
        _, _, terminated, truncated, info = e.step(STOP)
    assert truncated and not terminated
    assert (info["outcome"], info["suicide"]) == ("tie", False)
    assert (info["episode_return"], info["episode_length"]) == (-1.0, 7)
    assert info["episode"]["r"] == info["episode_return"]
    assert info["episode"]["l"] == info["episode_length"]


def test_a_dead_team_learner_sees_its_teams_result():
    # The learner bombs itself; its teammate and both enemies stand still: the rest of the
    # game is played out in the same step and ends at the step limit, a tie (reward -1).
    e = env_gym.PommermanGymEnv("team", opponent="static", max_steps=40)
    e.reset(seed=2)
    e.step(LAY_BOMB)
    for _ in range(8):
        _, reward, terminated, truncated, info = e.step(STOP)
        assert not (terminated or truncated)
    _, reward, terminated, truncated, info = e.step(STOP)
    assert not e.state.agents[0].alive and info["step_count"] == 40
    assert (reward, terminated, truncated, info["result"]) == (-1.0, False, True, "Tie")
    # Its team tied: a tie for it, though it died by its own bomb 31 steps earlier.
    assert (info["outcome"], info["suicide"], info["episode_length"]) == ("tie", True, 10)


def test_planes_and_dict_observations_are_the_learners():
    planes = env_gym.PommermanGymEnv("ffa", opponent="rule-based", learner=2)
    obs, info = planes.reset(seed=5)
    assert info["learner"] == 2
    want = FeatureEncoder(planes.config, 2).encode(observe(planes.state, 2))
    assert obs.dtype == np.float32 and np.array_equal(obs, want)
    as_dict = env_gym.PommermanGymEnv("team", opponent="static", observation="dict", learner=1)
    obs, _ = as_dict.reset(seed=5)
    raw = observe(as_dict.state, 1)
    assert as_dict.observation_space.contains(obs)
    assert np.array_equal(obs["board"], raw["board"]) and 5 in obs["board"]  # fog
    assert tuple(obs["position"]) == raw["position"] and obs["teammate"] == 13
    assert list(obs["enemies"]) == [10, 12, 9] and list(obs["alive"]) == [1, 1, 1, 1]
    for key in ("bomb_blast_strength", "bomb_life", "bomb_moving_direction", "flame_life"):
        assert np.array_equal(obs[key], raw[key])
    assert (obs["ammo"], obs["blast_strength"], obs["can_kick"]) == (1, 2, 0)


def test_random_seat_and_per_seat_opponents():
    e = env_gym.PommermanGymEnv("ffa", opponent=["static", "random", "rule-based"],
                                learner="random")
    seats = set()
    for seed in range(12):
        _, info = e.reset(seed=seed)
        seats.add(info["learner"])
        assert sorted(e.opponents) == sorted({0, 1, 2, 3} - {info["learner"]})
        names = [e.opponents[s].name for s in sorted(e.opponents)]
        assert names == ["static", "random", "rule-based"]
    assert len(seats) > 1


def test_rgb_array_and_ansi_render():
    e = gymnasium.make(env_gym.ENV_ID, config="mini", render_mode="rgb_array", cell_px=8)
    e.reset(seed=0)
    frame = e.render()
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    assert np.array_equal(frame, render_rgb(e.unwrapped.state, 8))
    text = env_gym.PommermanGymEnv("mini", render_mode="ansi")
    text.reset(seed=0)
    assert "step 0/800" in text.render()


@pytest.mark.parametrize("kwargs,message", [
    ({"observation": "pixels"}, "observation"),
    ({"opponent": "nobody"}, "unknown agent"),
    ({"opponent": ["static", "static"]}, "opponent seats"),
    ({"learner": 2}, "learner"),
    ({"render_mode": "human"}, "render_mode"),
    ({"max_steps": 0}, "max_steps"),
])
def test_bad_arguments_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        env_gym.PommermanGymEnv("mini", **kwargs)


def test_bad_actions_are_refused():
    e = env_gym.PommermanGymEnv("mini")
    with pytest.raises(RuntimeError, match="reset"):
        e.step(0)
    e.reset(seed=0)
    with pytest.raises(ValueError, match="not in"):
        e.step(6)


def test_planner_and_policy_opponents(tmp_path):
    # Agents registered by the packages above the game work once those are imported.
    import planner_service  # noqa: F401
    import workers  # noqa: F401
    from parameter_server.checkpoint import save_checkpoint
    from workers.model import initial_weights

    weights = initial_weights(8, seed=0)
    weights["actor.weight"][:] = 0.0
    weights["actor.bias"][:] = [0, 0, 0, 0, 0, 50]  # always Bomb: it dies at step 10
    save_checkpoint(tmp_path / "checkpoints", 3, weights, {},
                    [(k, tuple(v.shape)) for k, v in weights.items()], {}, 0.0)
    e = env_gym.PommermanGymEnv("OneVsOne-v0", opponent=f"policy:{tmp_path}")
    e.reset(seed=0)
    for t in range(1, 11):
        _, reward, terminated, truncated, info = e.step(STOP)
    assert (t, reward, terminated, info["winners"]) == (10, 1.0, True, [0])
    planner = env_gym.PommermanGymEnv("mini", opponent="mcts:8")
    planner.reset(seed=0)
    for _ in range(3):
        planner.step(STOP)
    assert planner.opponents[1].last_visits is not None
    assert sum(planner.opponents[1].last_visits) == 8


@pytest.mark.parametrize("observation", ["planes", "dict"])
@pytest.mark.parametrize("config, opponent, max_steps", [
    ("mini", "rule-based", None), ("mini", "static", None), ("mini", "rule-based-py", 60),
    ("OneVsOne-v0", "rule-based", None), ("OneVsOne-v0", "safe-random", 90),
    ("ffa", ["rule-based", "static", "rule-based-py"], None), ("team", "rule-based", None)])
def test_the_kernel_engine_plays_the_reference_engines_episodes(config, opponent, max_steps,
                                                                  observation):
    # The same seeds, the same learner actions: the same observations, rewards, ends and
    # infos step for step, whatever path each opponent's choice takes on the kernel (none
    # for Static, the packed state for the compiled agent, the observation dict for the
    # Python rule-based and safe-random agents, which read it).
    fast = env_gym.PommermanGymEnv(config, opponent=opponent, observation=observation,
                                   learner="random", max_steps=max_steps)
    slow = env_gym.PommermanGymEnv(config, opponent=opponent, observation=observation,
                                   learner="random", max_steps=max_steps, engine="reference")
    rng = np.random.default_rng(1)
    steps = 0
    for episode in range(8):
        got, want = fast.reset(seed=10 + episode), slow.reset(seed=10 + episode)
        assert same(got, want)
        over = False
        while not over:
            action = int(rng.choice(6, p=[0.3, 0.15, 0.15, 0.15, 0.15, 0.1]))  # few bombs
            got, want = fast.step(action), slow.step(action)
            assert same(got, want), (episode, steps)
            over = got[2] or got[3]
            steps += 1
        assert fast.state == slow.state
    assert steps > 100


def test_an_unknown_engine_is_refused():
    with pytest.raises(ValueError, match="engine"):
        env_gym.PommermanGymEnv("mini", engine="fast")


def test_a_planner_opponent_and_a_position_set_by_hand_on_both_engines():
    # A state-reading opponent (the search) is given the unpacked position on the kernel
    # engine and plays as on the reference; a position set through `state` restarts the
    # learner's feature tracking there, on both engines.
    import planner_service  # noqa: F401
    from env.config import get_config

    position = make_state("""
        0 . . . . . . .
        . + + + + + + .
        . + . . . . + .
        . + . . . . + .
        . + . . . . + .
        . + . . . . + .
        . + + + + + + .
        . . . . . . . 1
    """, config=get_config("mini"))
    want = FeatureEncoder(get_config("mini"), 0).encode(observe(position, 0))
    envs = [env_gym.PommermanGymEnv("mini", opponent="mcts:8", engine=engine)
            for engine in ("kernel", "reference")]
    for e in envs:
        e.reset(seed=3)
    for _ in range(6):
        got, other = (e.step(LAY_BOMB if e.state.step_count == 2 else STOP) for e in envs)
        assert same(got, other)
    for e in envs:
        e.state = position
        assert np.array_equal(e._observe(), want) and e.state == position
    got, other = (e.step(RIGHT) for e in envs)
    assert same(got, other) and got[4]["step_count"] == 1
