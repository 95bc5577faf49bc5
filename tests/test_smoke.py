"""A first end-to-end pass through the public API (detailed rule tests live beside it)."""
import env


def test_random_games_run_to_the_end():
    import numpy as np
    rng = np.random.default_rng(0)
    for seed in range(20):
        s = env.new_game("mini", seed)
        done = False
        while not done:
            s, rewards, done, info = env.step(s, [int(a) for a in rng.integers(6, size=2)])
        assert info["result"] in (env.Result.Win, env.Result.Tie)
        assert s.step_count <= 800


def test_state_json_round_trip_of_a_fresh_game():
    s = env.new_game("ffa", 3)
    assert env.state_from_dict(env.state_to_dict(s)) == s
