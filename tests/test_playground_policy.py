"""A trained policy as an agent of the public playground (`workers.make_playground_agent`):
played through a playground-shaped agent interface (a stand-in ``pommerman`` package with
the playground's BaseAgent/character split and plain-Enum constants, and a game loop that
hands the agent the playground's observation types), it chooses exactly what the
``policy:`` agent chooses on the same positions."""
from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest

import workers
from env import new_game
from env.agents import make_agent
from env.constants import GameType
from env.observe import observe
from env.rules import step
from parameter_server.checkpoint import save_checkpoint
from workers import playground_policy
from workers.model import initial_weights
from workers.policy_agent import PolicyAgent, load_policy

STAND_IN = {
    "__init__.py": "",
    "characters.py": """
        class Bomber:
            # The playground keeps an agent's body here; its env calls reset() on it.
            def __init__(self, agent_id=None, game_type=None):
                self.agent_id, self.game_type = agent_id, game_type
                self.position, self.is_alive, self.resets = None, True, 0

            def reset(self, position=None, is_alive=True):
                self.position, self.is_alive = position, is_alive
                self.resets += 1
    """,
    "agents/__init__.py": """
        from .. import characters

        class BaseAgent:
            def __init__(self, character=characters.Bomber):
                self._character = character

            def __getattr__(self, attr):
                return getattr(self._character, attr)

            def act(self, obs, action_space):
                raise NotImplementedError()

            def episode_end(self, reward):
                pass

            def init_agent(self, id_, game_type):
                self._character = self._character(id_, game_type)

            def shutdown(self):
                pass
    """,
    "constants.py": """
        from enum import Enum
        Item = Enum("Item", [(n, i) for i, n in enumerate(
            "Passage Rigid Wood Bomb Flames Fog ExtraBomb IncrRange Kick AgentDummy "
            "Agent0 Agent1 Agent2 Agent3".split())])
        GameType = Enum("GameType", [("FFA", 1), ("Team", 2), ("TeamRadio", 3),
                                     ("OneVsOne", 4)])
    """,
}


@pytest.fixture
def playground(tmp_path, monkeypatch):
    """The stand-in ``pommerman`` importable, the module's base-class cache cleared."""
    for name, text in STAND_IN.items():
        path = tmp_path / "pommerman" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(playground_policy, "_BASES", {})
    yield __import__("pommerman.constants").constants
    for name in [m for m in sys.modules if m == "pommerman" or m.startswith("pommerman.")]:
        del sys.modules[name]


def _run(tmp_path, board=8):
    # An untrained network whose four moves are brought level (Stop and Bomb ruled out) at
    # one start position, so that its greedy choice depends on the position: the initial
    # head alone prefers one action everywhere.
    import torch

    from env.config import get_config
    from env.features import FeatureEncoder
    from workers.model import model_for_weights

    weights = initial_weights(board, seed=3)
    cfg = get_config("OneVsOne-v0" if board == 8 else "team")
    x = torch.from_numpy(FeatureEncoder(cfg, 0).encode(observe(new_game(cfg, 99), 0)))[None]
    with torch.no_grad():
        logits = model_for_weights(weights)(x).logits[0].numpy()
    weights["actor.bias"][:] = weights["actor.bias"] - logits
    weights["actor.bias"][[0, 5]] = -50.0
    layout = [(k, tuple(v.shape)) for k, v in weights.items()]
    save_checkpoint(tmp_path / "run" / "checkpoints", 5, weights, {}, layout, {}, 0.0)
    return tmp_path / "run"


def _as_the_playground_gives_it(obs: dict, constants) -> dict:
    """Our observation with the playground's types: Item members, numpy-integer tuples."""
    out = dict(obs)
    out["teammate"] = constants.Item(int(obs["teammate"]))
    out["enemies"] = [constants.Item(int(e)) for e in obs["enemies"]]
    out["position"] = tuple(np.int64(v) for v in obs["position"])
    return out


def _playground_games(agent, config, games, constants, seed=0, steps=60):
    """Games run the way the playground's env runs them: init_agent once, the character's
    reset at every game, act(obs, action_space) per step, episode_end(reward) at the end.
    Yields (observation as ours, action chosen) per step."""
    agent.init_agent(0, constants.GameType[GameType(config.game_type).name])
    for g in range(games):
        agent.reset(position=(0, 0), is_alive=True)  # BaseAgent forwards it to the character
        state = new_game(config, seed + g)
        others = [make_agent("random", seed=g * 7 + i) for i in range(1, config.num_agents)]
        for i, o in enumerate(others, 1):
            o.init_agent(i, config)
        for _ in range(steps):
            obs = observe(state, 0)
            action = agent.act(_as_the_playground_gives_it(obs, constants), None)
            yield obs, action
            joint = [action] + [o.act(observe(state, i)) for i, o in enumerate(others, 1)]
            result = step(state, joint)
            state = result.state
            if result.done or not state.agents[0].alive:
                break
        agent.episode_end(int(result.rewards[0]))


def test_it_subclasses_the_playgrounds_base_agent_and_plays_like_the_policy(tmp_path,
                                                                            playground):
    from env.config import get_config
    from pommerman.agents import BaseAgent

    run = _run(tmp_path)
    agent = workers.make_playground_agent(run, mode="greedy")
    assert isinstance(agent, BaseAgent) and "reset" not in type(agent).__dict__
    version, model, file = load_policy(run)
    reference = PolicyAgent(model, "greedy", None, str(file), version)
    config = get_config("OneVsOne-v0")
    reference.init_agent(0, config)
    actions, last_step = [], None
    for obs, action in _playground_games(agent, config, 3, playground, steps=30):
        if last_step is not None and obs["step_count"] < last_step:
            reference.reset()
        last_step = obs["step_count"]
        assert action == reference.act(obs)
        actions.append(action)
    assert len(set(actions)) > 1  # it reads the board: not one action throughout
    assert agent.resets == 3 and agent.agent_id == 0  # the character, as the env sees it
    assert agent._policy_config.name == "OneVsOne-v0"


def test_sampling_is_seeded_and_four_player_games_find_their_config(tmp_path, playground):
    from env.config import get_config

    run = _run(tmp_path, board=11)
    runs = []
    for _ in range(2):
        agent = workers.make_playground_agent(run, mode="sample", seed=4)
        runs.append([a for _, a in _playground_games(agent, get_config("team"), 2,
                                                     playground, steps=30)])
    assert runs[0] == runs[1] and len(set(runs[0])) > 2
    assert agent._policy_config.name == "team"


def test_without_the_playground_it_is_a_plain_class_with_the_same_interface(tmp_path,
                                                                           monkeypatch):
    from env.config import get_config

    monkeypatch.setitem(sys.modules, "pommerman", None)
    monkeypatch.setattr(playground_policy, "_BASES", {})
    agent = workers.make_playground_agent(_run(tmp_path))
    assert type(agent) is playground_policy.PlaygroundPolicy
    agent.init_agent(1, GameType.OneVsOne)  # our GameType (an IntEnum) does as well
    obs = observe(new_game(get_config("OneVsOne-v0"), 0), 1)
    assert 0 <= agent.act(obs, None) < 6


@pytest.mark.parametrize("change,message", [
    (lambda o: o.pop("board"), "lacks board"),
    (lambda o: o.update(board=np.zeros((8, 7))), "square"),
    (lambda o: o.update(flame_life=np.zeros((4, 4))), "flame_life has shape"),
    (lambda o: o.update(teammate="Agent2"), "teammate must be an item code"),
    (lambda o: o.update(position=(1, 2, 3)), r"\(row, col\)"),
])
def test_bad_observations_are_refused_by_name(tmp_path, change, message):
    from env.config import get_config

    agent = workers.make_playground_agent(_run(tmp_path))
    agent.init_agent(0, GameType.OneVsOne)
    obs = observe(new_game(get_config("OneVsOne-v0"), 0), 0)
    change(obs)
    with pytest.raises(ValueError, match=message):
        agent.act(obs, None)


def test_refusals(tmp_path):
    with pytest.raises(ValueError, match="mode must be one of"):
        workers.make_playground_agent(_run(tmp_path), mode="best")
    with pytest.raises(ValueError, match="policy"):
        workers.make_playground_agent(tmp_path / "nothing-here")
    agent = workers.make_playground_agent(_run(tmp_path))
    with pytest.raises(ValueError, match="init_agent"):
        agent.act({}, None)
    agent.init_agent(0, 3)
    from env.config import get_config
    with pytest.raises(ValueError, match="TeamRadio"):
        agent.act(observe(new_game(get_config("team"), 0), 0), None)
