"""Observations against the spec's observation table: keys, types, shapes, flame life,
fog (team only) and teammate/enemies per game type."""
from __future__ import annotations

import numpy as np
import pytest

import env
from env.constants import FOG, LAY_BOMB, RIGHT, STOP, Item
from env.observe import GAME_ENV, observe, observe_all
from env.state import Bomb, Flame

KEYS = {"alive", "board", "bomb_blast_strength", "bomb_life", "bomb_moving_direction",
        "flame_life", "game_type", "game_env", "position", "blast_strength", "can_kick",
        "teammate", "ammo", "enemies", "step_count"}
MAPS = ("bomb_blast_strength", "bomb_life", "bomb_moving_direction", "flame_life")


@pytest.mark.parametrize("config", ["OneVsOne-v0", "mini", "ffa", "team"])
def test_keys_types_and_shapes(config):
    s = env.new_game(config, 0)
    n = s.config.board_size
    for obs, a in zip(observe_all(s), s.agents):
        assert set(obs) == KEYS  # no "message": that is the Radio (v2) env only
        assert isinstance(obs["board"], np.ndarray)
        assert obs["board"].dtype == np.uint8 and obs["board"].shape == (n, n)
        for key in MAPS:
            assert obs[key].dtype == np.float64 and obs[key].shape == (n, n)
        assert isinstance(obs["position"], tuple) and len(obs["position"]) == 2
        assert all(isinstance(v, np.int64) for v in obs["position"])
        assert obs["position"] == divmod(a.position, n)
        assert type(obs["ammo"]) is int and obs["ammo"] == 1
        assert type(obs["blast_strength"]) is int and obs["blast_strength"] == 2
        assert type(obs["can_kick"]) is bool and obs["can_kick"] is False
        assert isinstance(obs["teammate"], Item)
        assert isinstance(obs["enemies"], list) and all(isinstance(e, Item)
                                                        for e in obs["enemies"])
        assert obs["alive"] == [10 + i for i in range(s.config.num_agents)]
        assert type(obs["game_type"]) is int and obs["game_type"] == int(s.config.game_type)
        assert obs["game_env"] == GAME_ENV == "pommerman.envs.v0:Pomme"
        assert obs["step_count"] == 0


def test_board_is_a_copy():
    s = env.new_game("mini", 1)
    obs = observe(s, 0)
    obs["board"][:] = 1
    assert observe(s, 0)["board"].tolist() != obs["board"].tolist()
    assert bytes(observe(s, 0)["board"].reshape(-1)) == s.board


def test_game_types():
    assert {int(env.get_config(c).game_type) for c in ("OneVsOne-v0", "mini")} == {4}
    assert int(env.get_config("ffa").game_type) == 1
    assert int(env.get_config("team").game_type) == 2


def test_teammate_and_enemies_per_game_type():
    one = observe_all(env.new_game("OneVsOne-v0", 0))
    assert one[0]["teammate"] == Item.AgentDummy and one[0]["enemies"] == [Item.Agent1]
    assert one[1]["enemies"] == [Item.Agent0]
    ffa = observe_all(env.new_game("ffa", 0))
    assert ffa[0]["teammate"] == Item.AgentDummy
    assert ffa[2]["enemies"] == [Item.Agent0, Item.Agent1, Item.Agent3]
    team = observe_all(env.new_game("team", 0))
    assert team[0]["teammate"] == Item.Agent2 and team[2]["teammate"] == Item.Agent0
    assert team[1]["teammate"] == Item.Agent3 and team[3]["teammate"] == Item.Agent1
    assert team[0]["enemies"] == [Item.Agent1, Item.Agent3, Item.AgentDummy]
    assert team[1]["enemies"] == [Item.Agent0, Item.Agent2, Item.AgentDummy]


def test_bomb_maps_and_flame_life_is_life_plus_one():
    s = env.new_game("OneVsOne-v0", 3)
    s = s.replace(bombs=(Bomb(2 * 8 + 2, 9, 3, RIGHT, 1),),
                  flames=(Flame(5 * 8 + 5, 2), Flame(5 * 8 + 6, 1), Flame(5 * 8 + 7, 0)))
    obs = observe(s, 0)
    assert obs["bomb_blast_strength"][2, 2] == 3 and obs["bomb_life"][2, 2] == 9
    assert obs["bomb_moving_direction"][2, 2] == RIGHT
    assert np.count_nonzero(obs["bomb_life"]) == 1
    assert obs["flame_life"][5, 5:8].tolist() == [3.0, 2.0, 1.0]
    assert np.count_nonzero(obs["flame_life"]) == 3


def test_a_laid_bomb_shows_life_9_and_flames_3_2_1():
    s = env.new_game("OneVsOne-v0", 0)
    s = env.step(s, [LAY_BOMB, STOP]).state
    obs = observe(s, 0)
    r, c = obs["position"]
    assert obs["bomb_life"][r, c] == 9 and obs["bomb_blast_strength"][r, c] == 2
    assert obs["board"][r, c] == 10  # the agent is drawn over its bomb
    assert obs["ammo"] == 0
    seen = []
    for _ in range(12):
        s = env.step(s, [STOP, STOP]).state
        fl = observe(s, 1)["flame_life"]
        if fl.any():
            seen.append(sorted(set(fl[fl > 0].tolist())))
    assert seen == [[3.0], [2.0], [1.0]]


def test_dead_agents_are_left_out_of_alive_but_still_observe():
    s = env.new_game("ffa", 0)
    s = s.replace(agents=tuple(a._replace(alive=a.id != 1) for a in s.agents))
    obs = observe_all(s)
    assert len(obs) == 4 and obs[1]["alive"] == [10, 12, 13]


def _window(position, n, v=4):
    r, c = position
    w = np.zeros((n, n), dtype=bool)
    w[max(0, r - v):r + v + 1, max(0, c - v):c + v + 1] = True
    return w


def test_fog_outside_the_view_window_in_team_only():
    s = env.new_game("team", 2)
    n = 11
    true_board = np.frombuffer(s.board, np.uint8).reshape(n, n)
    for obs in observe_all(s):
        w = _window(obs["position"], n)
        assert (obs["board"][~w] == FOG).all()
        assert (obs["board"][w] == true_board[w]).all()
    for config in ("ffa", "OneVsOne-v0", "mini"):
        full = env.new_game(config, 2)
        for obs in observe_all(full):
            assert not (obs["board"] == FOG).any()


def test_fog_hides_bombs_and_flames_out_of_view():
    s = env.new_game("team", 0)
    # Agent 0 is at (1,1): it sees rows and columns 0..5 (view 4, inclusive).
    s = s.replace(bombs=(Bomb(5 * 11 + 5, 7, 2, 0, 2), Bomb(6 * 11 + 5, 7, 2, 0, 2)),
                  flames=(Flame(1 * 11 + 5, 1), Flame(1 * 11 + 6, 1)))
    obs = observe(s, 0)
    assert obs["position"] == (1, 1)
    assert obs["bomb_life"][5, 5] == 7 and obs["bomb_life"][6, 5] == 0
    assert obs["flame_life"][1, 5] == 2 and obs["flame_life"][1, 6] == 0
    # Agent 1 at (9,1) sees rows 5..10 and columns 0..5: both bombs, neither flame.
    other = observe(s, 1)
    assert other["bomb_life"][6, 5] == 7 and other["bomb_life"][5, 5] == 7
    assert other["flame_life"].sum() == 0


@pytest.mark.parametrize("config, teams", [
    ("mini", {0: (0,), 1: (1,)}),
    ("ffa", {0: (0,), 1: (1,), 2: (2,), 3: (3,)}),
    ("team", {0: (0, 2), 1: (1, 3), 2: (0, 2), 3: (1, 3)}),
])
def test_team_of_each_agent(config, teams):
    cfg = env.get_config(config)
    assert {i: cfg.team_of(i) for i in range(cfg.num_agents)} == teams


def test_team_of_an_agent_outside_the_game_is_refused():
    with pytest.raises(ValueError, match="agent 2 is not in a mini game"):
        env.get_config("mini").team_of(2)
