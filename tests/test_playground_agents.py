"""Agents written for the public playground as players here (``playground:pkg.mod.Class``):
the observation they get matches the playground's field by field, the lifecycle calls
(init_agent once, episode_end with the reward), seeded action_space sampling, errors."""
from __future__ import annotations

import json
import sys
import textwrap

import numpy as np
import pytest
from click.testing import CliRunner

import playground_style_agents as psa
from cli import main
from env.agents import PlaygroundAgent, make_agent
from env.constants import GameType, Item
from env.observe import GAME_ENV, observe
from env.play import play_game
from env.replays.replay import record_game, replay

SPEC = "playground:playground_style_agents."
MAPS = ("bomb_blast_strength", "bomb_life", "bomb_moving_direction", "flame_life")


def _check_like_the_playground(got: dict, want: dict) -> None:
    """``got`` (what the playground agent received) is the playground's observation of the
    same position: the same keys, values and Python/numpy types."""
    assert set(got) == set(want) == {
        "alive", "board", "bomb_blast_strength", "bomb_life", "bomb_moving_direction",
        "flame_life", "game_type", "game_env", "position", "blast_strength", "can_kick",
        "teammate", "ammo", "enemies", "step_count"}
    assert got["board"].dtype == np.uint8 and np.array_equal(got["board"], want["board"])
    for key in MAPS:
        assert got[key].dtype == np.float64 and np.array_equal(got[key], want[key]), key
    assert isinstance(got["position"], tuple) and got["position"] == want["position"]
    assert all(isinstance(v, (int, np.integer)) for v in got["position"])
    for key in ("ammo", "blast_strength", "step_count", "game_type"):
        assert type(got[key]) is int and got[key] == want[key], key
    assert type(got["can_kick"]) is bool and got["can_kick"] == want["can_kick"]
    assert got["teammate"].value == want["teammate"].value
    assert [e.value for e in got["enemies"]] == [e.value for e in want["enemies"]]
    assert got["alive"] == want["alive"] and all(type(a) is int for a in got["alive"])
    assert got["game_env"] == GAME_ENV


@pytest.mark.parametrize("config,seat", [("OneVsOne-v0", 0), ("mini", 1), ("ffa", 2),
                                         ("team", 3)])
def test_the_observation_matches_the_playground_field_by_field(config, seat):
    psa.Recorder.instances.clear()
    agent = make_agent(SPEC + "Recorder", seed=3)
    specs = ["random"] * (4 if config in ("ffa", "team") else 2)
    players = [agent if i == seat else s for i, s in enumerate(specs)]
    rep = record_game(config, players, seed=5, max_steps=60)
    states = list(replay(rep))
    inner = psa.Recorder.instances[-1]
    alive_steps = [s for s in states[:-1] if s.agents[seat].alive]
    assert len(inner.observations) == len(alive_steps) > 0
    for got, state in zip(inner.observations, alive_steps):
        _check_like_the_playground(got, observe(state, seat))
    if config == "team":
        assert inner.observations[0]["teammate"].value == 10 + (seat + 2) % 4
        assert 5 in inner.observations[0]["board"]  # fog outside the view
    # The lifecycle: init_agent once with the playground's GameType, episode_end once.
    ((agent_id, game_type),) = inner.init_calls
    assert agent_id == seat and game_type.value == int(GameType[game_type.name])
    assert game_type.name == {"OneVsOne-v0": "OneVsOne", "mini": "OneVsOne", "ffa": "FFA",
                              "team": "Team"}[config]
    assert inner.rewards == [rep.result["rewards"][seat]]


def test_init_agent_once_per_seat_and_a_fresh_instance_for_another_seat():
    psa.Recorder.instances.clear()
    agent = make_agent(SPEC + "Recorder", seed=0)
    first = agent.inner
    for game in range(3):
        play_game("mini", [agent, make_agent("static")], seed=game)
    assert agent.inner is first and first.init_calls == [(0, GameType.OneVsOne)]
    assert len(first.rewards) == 3
    assert first.shutdowns == 0
    play_game("mini", [make_agent("static"), agent], seed=9)
    assert agent.inner is not first and agent.inner.init_calls == [(1, GameType.OneVsOne)]
    assert first.shutdowns == 1  # the instance replaced for the new seat was shut down


def test_shutdown_reaches_the_playground_agent_when_its_owner_is_done():
    # The playground calls shutdown() from env.close(); here each driver calls it on the
    # agents it built (a match's games, a recorded replay, the Gymnasium opponents) and
    # PommermanEnv.close() on the agents it was given.
    from env.adapters.pomme_env import PommermanEnv

    psa.Recorder.instances.clear()
    record_game("mini", [SPEC + "Recorder", "static"], seed=1, max_steps=20)
    assert [r.shutdowns for r in psa.Recorder.instances] == [1]
    psa.Recorder.instances.clear()
    agent = make_agent(SPEC + "Recorder", seed=0)
    env = PommermanEnv("mini", agents=[agent, make_agent("static")])
    env.run_episode(seed=3)
    assert agent.inner.shutdowns == 0
    env.close()
    assert agent.inner.shutdowns == 1
    gym_mod = pytest.importorskip("env.adapters.gym")
    psa.Recorder.instances.clear()
    genv = gym_mod.PommermanGymEnv("mini", opponent=SPEC + "Recorder")
    genv.reset(seed=0)
    genv.reset(seed=1)  # the first episode's opponent is done
    # The first instance only checked the spec in the constructor.
    assert [r.shutdowns for r in psa.Recorder.instances] == [1, 1, 0]
    genv.close()
    assert [r.shutdowns for r in psa.Recorder.instances] == [1, 1, 1]


def test_action_space_sampling_is_seeded_so_games_replay():
    a = record_game("mini", [SPEC + "Recorder", "random"], seed=11, max_steps=40)
    b = record_game("mini", [SPEC + "Recorder", "random"], seed=11, max_steps=40)
    c = record_game("mini", [SPEC + "Recorder", "random"], seed=12, max_steps=40)
    assert a.actions == b.actions and a.actions != c.actions
    space = make_agent(SPEC + "Recorder", seed=1).action_space
    assert space.n == 6 and space.contains(5) and not space.contains(6)
    assert not space.contains(True) and 3 in space
    assert {space.sample() for _ in range(200)} == set(range(6))


def test_a_playground_heuristic_plays_matches_from_the_cli():
    args = ["play", "--config", "mini", "--agents", SPEC + "WanderBomber,static",
            "--games", "6", "--seed", "2", "--json"]
    serial = CliRunner().invoke(main, args + ["--procs", "1"])
    assert serial.exit_code == 0, serial.output
    parallel = CliRunner().invoke(main, args + ["--procs", "2"])
    assert parallel.exit_code == 0, parallel.output
    s, p = json.loads(serial.output), json.loads(parallel.output)
    for key in ("slots", "mean_episode_length"):
        if key == "slots":
            for a, b in zip(s[key], p[key]):
                a.pop("decisions_per_s"), b.pop("decisions_per_s")
        assert s[key] == p[key]
    slot0 = s["slots"][0]
    assert slot0["wins"] + slot0["ties"] + slot0["losses"] == 6
    # It bombs wood and runs: it wins some games against a static opponent.
    assert slot0["wins"] > 0


def test_a_playground_agent_as_the_training_opponent():
    from workers.rollout import Match

    match = Match("mini", SPEC + "WanderBomber", seed=4)
    reports = []
    for _ in range(400):
        _, report = match.advance(0)
        if report:
            reports.append(report)
    opponent = match.opponents[1 - match.learner]
    assert isinstance(opponent, PlaygroundAgent)
    assert reports and reports[0]["result"] in ("win", "tie", "loss")


def test_answers_are_converted_or_refused():
    assert make_agent(SPEC + "AnswersWithAnEnum", seed=0).act(
        observe(__import__("env").new_game("mini", 0), 0)) == 5
    twice = make_agent(SPEC + "AnswersTwice", seed=0)
    with pytest.raises(ValueError, match="radio"):
        twice.act(observe(__import__("env").new_game("mini", 0), 0))


@pytest.mark.parametrize("spec,message", [
    ("playground", "needs a class"),
    ("playground:NoDots", "package.module.Class"),
    ("playground:no_such_module_here.Agent", "cannot import"),
    ("playground:playground_style_agents.Missing", "no class"),
    ("playground:playground_style_agents.NeedsArguments", "no arguments"),
    ("playground:playground_style_agents.STOP", "no class"),
])
def test_bad_specs_are_refused_clearly(spec, message):
    with pytest.raises(ValueError, match=message):
        make_agent(spec, seed=0)


def test_the_playgrounds_own_enums_when_its_package_is_installed(tmp_path, monkeypatch):
    # A stand-in for the playground's package with its constants module as it defines them
    # (plain Enums, not IntEnums): the adapter hands those members to the agent.
    package = tmp_path / "pommerman"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "constants.py").write_text(textwrap.dedent("""
        from enum import Enum
        Item = Enum("Item", [(n, i) for i, n in enumerate(
            "Passage Rigid Wood Bomb Flames Fog ExtraBomb IncrRange Kick AgentDummy "
            "Agent0 Agent1 Agent2 Agent3".split())])
        GameType = Enum("GameType", [("FFA", 1), ("Team", 2), ("TeamRadio", 3),
                                     ("OneVsOne", 4)])
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in [m for m in sys.modules if m == "pommerman" or m.startswith("pommerman.")]:
        monkeypatch.delitem(sys.modules, name)
    try:
        from pommerman import constants

        psa.Recorder.instances.clear()
        agent = make_agent(SPEC + "Recorder", seed=0)
        play_game("team", [agent] + [make_agent("static") for _ in range(3)], seed=1)
        inner = psa.Recorder.instances[-1]
        assert inner.init_calls == [(0, constants.GameType.Team)]
        obs = inner.observations[0]
        assert obs["teammate"] is constants.Item.Agent2
        assert obs["enemies"] == [constants.Item.Agent1, constants.Item.Agent3,
                                  constants.Item.AgentDummy]
    finally:
        for name in [m for m in sys.modules if m == "pommerman" or m.startswith("pommerman.")]:
            del sys.modules[name]
    assert Item.AgentDummy == 9


def test_agents_on_the_global_generators_repeat_a_match_with_its_seed():
    # Four identical runs of the same match (and one in two processes) give the same games:
    # the wrapper seeds random and numpy.random at every game.
    args = ["play", "--config", "mini", "--agents", SPEC + "GlobalRandomWalker,static",
            "--games", "8", "--seed", "5", "--json", "--no-progress"]
    runs = []
    for extra in ([], [], [], ["--procs", "2"]):
        result = CliRunner().invoke(main, args + extra)
        assert result.exit_code == 0, result.output
        out = json.loads(result.stdout)
        runs.append([(s["wins"], s["ties"], s["losses"], s["suicides"]) for s in out["slots"]]
                    + [out["mean_episode_length"]])
    assert runs[0] == runs[1] == runs[2] == runs[3]
    other = CliRunner().invoke(main, args[:-3] + ["6", "--json", "--no-progress"])
    assert json.loads(other.stdout)["mean_episode_length"] != runs[0][-1]


def test_a_playground_that_prints_on_import_leaves_stdout_clean(tmp_path, monkeypatch):
    # The playground prints "Import error NSDE! ..." to stdout when imported without a
    # display: play --json must still print JSON and nothing else.
    (tmp_path / "noisy_playground_agents.py").write_text(textwrap.dedent("""
        print("Import error NSDE! You will not be able to render --> no display")

        class Agent:
            def act(self, obs, action_space):
                return 0
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    result = CliRunner().invoke(main, ["play", "--agents",
                                       "playground:noisy_playground_agents.Agent,static",
                                       "--games", "2", "--json", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["games"] == 2
    assert "Import error NSDE!" in result.stderr


def test_a_missing_playground_is_named_with_the_install_line(monkeypatch):
    from importlib import metadata

    monkeypatch.setitem(sys.modules, "pommerman", None)  # not importable, whatever is here
    real_version = metadata.version
    fake = {"gym": "0.26.2", "pyglet": "2.0.10"}  # the versions a bare pip would pick
    monkeypatch.setattr(metadata, "version", lambda d: fake.get(d) or real_version(d))
    result = CliRunner().invoke(main, ["play", "--agents",
                                       "playground:pommerman.agents.SimpleAgent,static",
                                       "--games", "1"])
    assert result.exit_code == 1
    text = " ".join(result.output.split())
    assert "cannot import 'pommerman.agents'" in text
    assert "gym 0.26.2 is installed; the playground needs gym==0.10.5" in text
    assert "pyglet 2.0.10 is installed; the playground needs pyglet<2" in text
    assert "pip install -e '.[playground]'" in text
    assert "pip install --no-deps git+https://github.com/MultiAgentLearning/playground" in text
    # A module that is not the playground's gets no playground advice.
    plain = CliRunner().invoke(main, ["play", "--agents",
                                      "playground:no_such_module_here.Agent,static"])
    assert "cannot import" in plain.output and "playground]" not in plain.output


def test_a_playground_that_fails_inside_is_named_too(tmp_path, monkeypatch):
    # pyglet 2 breaks the playground's graphics module with an AttributeError; an agent
    # module that imports the playground gets the install advice as well.
    from importlib import metadata

    (tmp_path / "pommerman").mkdir()
    (tmp_path / "pommerman" / "__init__.py").write_text(
        "import types\nOrderedGroup = types.SimpleNamespace().OrderedGroup\n")
    (tmp_path / "my_agents.py").write_text("import pommerman\n\nclass A:\n"
                                           "    def act(self, obs, space):\n        return 0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    real_version = metadata.version
    monkeypatch.setattr(metadata, "version",
                        lambda d: "2.0.10" if d == "pyglet" else real_version(d))
    try:
        with pytest.raises(ValueError) as caught:
            make_agent("playground:my_agents.A", seed=0)
    finally:
        for name in ("pommerman", "my_agents"):
            sys.modules.pop(name, None)
    text = str(caught.value)
    assert "AttributeError" in text and "OrderedGroup" in text
    assert "pyglet 2.0.10 is installed; the playground needs pyglet<2" in text
