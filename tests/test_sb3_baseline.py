"""The stable-baselines3 baseline (``[sb3]`` extra): the features extractor for the 28 planes,
the PPO recipe, its policy evaluated by the project's own evaluator, a budgeted run that
`pi-a3c summarize` reads, and (slow) PPO learning in a few thousand steps."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

sb3 = pytest.importorskip("stable_baselines3")

from click.testing import CliRunner  # noqa: E402

from cli import main  # noqa: E402
from env.adapters.gym import PommermanGymEnv  # noqa: E402
from experiments import sb3_baseline as base  # noqa: E402
from workers.model import ActorCritic  # noqa: E402
from experiments.summary import summarize  # noqa: E402


def test_cnn_policy_alone_fails_and_the_extractor_is_the_papers_trunk():
    env = PommermanGymEnv("mini")
    # The problem the extractor solves: NatureCNN refuses float planes.
    with pytest.raises(AssertionError, match="NatureCNN only with images"):
        sb3.PPO("CnnPolicy", env)
    model = base.make_ppo(env, seed=0, batch_size=128)  # one env: 128-step rollouts
    extractor = model.policy.features_extractor
    assert isinstance(extractor, base.PlanesExtractor) and extractor.features_dim == 128
    ours = ActorCritic(8)
    trunk = sum(p.numel() for n, p in ours.named_parameters() if n.split(".")[0] in
                ("conv", "dense"))
    assert sum(p.numel() for p in extractor.parameters()) == trunk
    # The heads sit on its 128 features: the whole policy is the project's network.
    assert sum(p.numel() for p in model.policy.parameters()) == sum(
        p.numel() for p in ours.parameters())
    with pytest.raises(ValueError, match=r"\[planes, n, n\]"):
        base.PlanesExtractor(__import__("gymnasium").spaces.Box(0, 1, (28, 8, 7)))


def test_sb3s_checker_passes_with_only_its_image_guesses():
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(PommermanGymEnv("mini", opponent="random"))
    # SB3 takes any 3-d box for an image; with the extractor none of these apply.
    expected = ("is an image but its `dtype`", "bounds are not in [0, 255]",
                "Treating image space as channels-last", "minimal resolution for an image")
    messages = [str(w.message) for w in caught]
    assert messages and all(any(e in m for e in expected) for m in messages), messages


def test_the_network_view_is_the_policys_distribution():
    env = PommermanGymEnv("mini", opponent="random")
    model = base.make_ppo(env, seed=1, batch_size=128)
    obs = np.stack([env.reset(seed=s)[0] for s in range(5)])
    x = torch.from_numpy(obs)
    net = base.SB3Network(model.policy, 8)
    with torch.no_grad():
        out = net(x)
        dist = model.policy.get_distribution(x).distribution
        values = model.policy.predict_values(x).squeeze(1)
    assert torch.allclose(torch.softmax(out.logits, 1), dist.probs, atol=1e-6)
    assert torch.allclose(out.value, values, atol=1e-6)
    # Greedy evaluation acts with the argmax, as SB3's own deterministic predict does.
    want, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(torch.argmax(out.logits, 1).numpy(), want)


def test_a_budgeted_run_leaves_what_summarize_reads(tmp_path):
    run = tmp_path / "exp" / "sb3-ppo" / "seed-1"
    lines = []
    # Against a random opponent (which soon dies by its own bombs) games are short, so the
    # evaluations are quick and the learner's training episodes end within the budget.
    done = base.train_sb3(run, "mini", "random", seed=1, duration_s=4.0, eval_every_s=2.0,
                          eval_games=2, n_envs=2, vec="dummy", max_steps=40,
                          log=lines.append, n_steps=32, batch_size=32)
    assert done["training_s"] >= 4.0 and done["frames"] > 0 and done["updates"] > 0
    assert json.loads((run / "FINISHED").read_text())["frames"] == done["frames"]
    assert (run / base.MODEL_FILE).exists()
    rows = __import__("workers.launch.eval_loop", fromlist=["read_rows"]).read_rows(run / "eval.csv")
    assert [r["mode"] for r in rows[-2:]] == ["greedy", "sampled"]
    assert rows[-1]["final"] == "1" and all(int(r["games"]) == 2 for r in rows)
    assert float(rows[-1]["time_s"]) >= 4.0 and int(rows[-1]["frames"]) == done["frames"]
    assert any("greedy win" in line for line in lines)
    summary = summarize(tmp_path / "exp")
    variant = summary["variants"]["sb3-ppo"]
    assert variant["finished"] == 1 and variant["frames"]["values"] == [done["frames"]]
    assert variant["training_episodes"]["values"][0] > 0  # the learner's episodes
    with pytest.raises(ValueError, match="holds a run already"):
        base.train_sb3(run, duration_s=1.0)


def test_the_cli_refuses_a_bad_opponent(tmp_path):
    result = CliRunner().invoke(main, ["sb3", "--out", str(tmp_path / "r"), "--opponent",
                                       "nobody", "--duration", "1s"])
    assert result.exit_code == 2 and "--opponent" in result.output


@pytest.mark.slow
def test_ppo_learns_to_stay_alive_in_a_few_thousand_steps():
    # Against Static every episode but a win ends at -1 (a death, or the tie at the step
    # limit), and discounting makes a later -1 cost less: PPO learns first to stop killing
    # itself. Its sampled policy dies by its own bombs less and lives longer after 8,192
    # steps (training games of 100 steps; evaluation as the project's: 800-step games).
    torch.set_num_threads(1)
    env = base.make_vec("mini", "static", 8, seed=0, vec="dummy", max_steps=100)
    try:
        model = base.make_ppo(env, seed=0, learning_rate=1e-3)
        (before,) = base.evaluate_sb3(model, "mini", "static", 40, seed=5, modes=("sampled",))
        model.learn(8192)
        (after,) = base.evaluate_sb3(model, "mini", "static", 40, seed=5, modes=("sampled",))
    finally:
        env.close()
    assert after.mean_length > 1.4 * before.mean_length, (before, after)
    assert after.suicides < before.suicides, (before, after)
