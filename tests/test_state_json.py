"""The state JSON exchange form (`state_to_dict` / `state_from_dict`), the reference's saved
state (`state_from_reference_json`) and `is_consistent`."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

import env
from boards import bomb, bombs_rc, draw, flame, flames_rc, make_state, pos
from env.constants import DOWN, LEFT, STOP, UP, GameType, Result
from env.state import State, StateFormatError, is_consistent, state_from_dict, \
    state_from_reference_json, state_to_dict


def _busy_state() -> State:
    """An 8x8 OneVsOne position with everything the format carries: bombs out of board order
    (one moving, one under its owner), three flames on one cell with different lives, items
    under wood and under flames, a kicker and a dead agent."""
    cells = {(2, 5): "b", (0, 0): "b", (3, 3): "*", (4, 4): "*", (5, 5): "+", (6, 6): "1",
             (1, 1): "#"}
    return make_state(draw(8, cells), config="OneVsOne-v0", dead={0: (2, 2)},
                      agents={0: dict(ammo=0, blast_strength=4), 1: dict(ammo=3, can_kick=True)},
                      bombs=[bomb(2, 5, life=3, strength=4, direction=LEFT, owner=0),
                             bomb(6, 6, life=9, owner=1), bomb(0, 0, life=7, owner=1)],
                      flames=[flame(3, 3, 1), flame(4, 4, 2, owners=[1]), flame(3, 3, 0),
                              flame(3, 3, 2, owners=[0, 1])],
                      items={(5, 5): "k", (4, 4): "e"}, step_count=17)


def _json_copy(d):
    return json.loads(json.dumps(d))


def test_round_trip_is_exact_and_keeps_bomb_and_flame_order():
    s = _busy_state()
    d = _json_copy(state_to_dict(s))
    back = state_from_dict(d)
    assert back == s and back.config == s.config
    assert bombs_rc(back) == [((2, 5), 3, 4, LEFT, 0), ((6, 6), 9, 2, 0, 1), ((0, 0), 7, 2, 0, 1)]
    assert flames_rc(back) == [((3, 3), 1), ((4, 4), 2), ((3, 3), 0), ((3, 3), 2)]
    assert back.items == s.items and back.agents == s.agents
    assert state_to_dict(back) == d
    # And the loaded copy plays on exactly as the original.
    for actions in ([STOP, LEFT], [STOP, UP], [STOP, STOP]):
        a, b = env.step(s, actions), env.step(back, actions)
        assert a.state == b.state and a.rewards == b.rewards and a.info == b.info
        s, back = a.state, b.state


def test_the_written_form_is_the_specs():
    d = state_to_dict(_busy_state())
    assert d["board"][2][5] == 3 and d["board"][6][6] == 11 and d["board"][3][3] == 4
    assert d["agents"][0] == {"id": 0, "position": [2, 2], "alive": False, "ammo": 0,
                              "blast_strength": 4, "can_kick": False}
    assert d["bombs"][0] == {"position": [2, 5], "life": 3, "blast_strength": 4,
                             "moving_direction": LEFT, "owner": 0}
    assert d["bombs"][1]["moving_direction"] is None
    assert d["flames"][:2] == [{"position": [3, 3], "life": 1},
                               {"position": [4, 4], "life": 2, "owners": [1]}]
    assert d["flames"][3]["owners"] == [0, 1]
    assert sorted(map(tuple, map(lambda e: (tuple(e[0]), e[1]), d["items"]))) == [
        ((4, 4), 6), ((5, 5), 8)]
    assert (d["board_size"], d["game_type"], d["max_steps"], d["step_count"]) == (
        8, int(GameType.OneVsOne), 800, 17)


@pytest.mark.parametrize("config", ["mini", "OneVsOne-v0", "ffa", "team"])
def test_round_trip_of_played_games(config):
    rng = np.random.default_rng(1)
    for seed in range(3):
        s = env.new_game(config, seed)
        for _ in range(40):
            assert state_from_dict(_json_copy(state_to_dict(s))) == s
            r = env.step(s, [int(a) for a in rng.choice(6, size=len(s.agents))])
            if r.done:
                break
            s = r.state


def _spec_only(s: State) -> dict:
    """The spec's required keys only (what a hand-written file may contain)."""
    d = state_to_dict(s)
    return {k: d[k] for k in ("step_count", "board", "agents", "bombs", "flames", "items")}


def test_the_optional_keys_pick_and_check_the_config():
    one = _busy_state()
    assert state_from_dict(_spec_only(one)).config.name == "OneVsOne-v0"
    four = env.new_game("team", 4)
    d = _spec_only(four)
    assert state_from_dict(d).config.name == "ffa"            # 4 agents, 11x11: FFA first
    assert state_from_dict({**d, "game_type": 2}).config.name == "team"
    assert state_from_dict({**d, "game_type": 1, "board_size": 11}).config.name == "ffa"
    assert state_from_dict(d, config="team").config.name == "team"
    short = state_from_dict({**d, "game_type": 2, "max_steps": 5})
    assert short.config.max_steps == 5 and short.config.blast_cap == 4
    r = env.step(short.replace(step_count=4), [STOP] * 4)
    assert (r.done, r.rewards, r.info) == (True, [-1] * 4, {"result": Result.Tie})
    assert state_from_dict({**d, "max_steps": 800}).config == env.get_config("ffa")


def _bad(mutate):
    d = state_to_dict(_busy_state())
    mutate(d)
    return d


MALFORMED = [
    (lambda d: d.pop("board"), "lacks key 'board'"),
    (lambda d: d.pop("agents"), "lacks key 'agents'"),
    (lambda d: d.__setitem__("board", d["board"][:-1]), "square"),
    (lambda d: d.__setitem__("board", []), "square"),
    (lambda d: d["board"][0].__setitem__(3, 14), r"board\[0\]\[3\] = 14"),
    (lambda d: d["board"][0].__setitem__(3, 5), r"board\[0\]\[3\] = 5"),
    (lambda d: d["board"][0].__setitem__(3, "0"), "must be an integer"),
    (lambda d: d.__setitem__("board_size", 11), "board_size 11 disagrees"),
    (lambda d: d.__setitem__("config", "nonesuch"), "unknown game config"),
    (lambda d: d.__setitem__("config", "ffa"), "board size 11"),
    (lambda d: (d.pop("config"), d.__setitem__("game_type", 9)), "game_type 9"),
    (lambda d: d.__setitem__("game_type", 1), "disagrees with config"),
    (lambda d: d.__setitem__("max_steps", 0), "max_steps = 0"),
    (lambda d: d.__setitem__("step_count", -1), "step_count = -1"),
    (lambda d: d.__setitem__("agents", d["agents"][:1]), "has 2 agents, state has 1"),
    (lambda d: d.__setitem__("agents", d["agents"][::-1]), "id order"),
    (lambda d: d["agents"][1].pop("ammo"), r"agents\[1\] lacks key 'ammo'"),
    (lambda d: d["agents"][1].__setitem__("ammo", 11), r"agents\[1\].ammo = 11"),
    (lambda d: d["agents"][1].__setitem__("ammo", True), "must be an integer"),
    (lambda d: d["agents"][1].__setitem__("blast_strength", 0), "blast_strength = 0"),
    (lambda d: d["agents"][1].__setitem__("can_kick", "yes"), "true or false"),
    (lambda d: d["agents"][1].__setitem__("alive", 1), "true or false"),
    (lambda d: d["agents"][1].__setitem__("position", [6, 8]), "off the 8x8 board"),
    (lambda d: d["agents"][1].__setitem__("position", [6]), r"must be \[row, col\]"),
    (lambda d: d["agents"].__setitem__(1, [6, 6]), "must be an object"),
    (lambda d: d.__setitem__("bombs", {"position": [0, 0]}), "bombs must be a list"),
    (lambda d: d["bombs"][0].pop("life"), r"bombs\[0\] lacks key 'life'"),
    (lambda d: d["bombs"][0].__setitem__("life", 0), "has exploded"),
    (lambda d: d["bombs"][0].__setitem__("life", 10), r"life 1\.\.9"),
    (lambda d: d["bombs"][0].__setitem__("moving_direction", 5), "moving_direction = 5"),
    (lambda d: d["bombs"][0].__setitem__("owner", 2), "owner = 2"),
    (lambda d: d["bombs"][0].__setitem__("blast_strength", 0), "blast_strength = 0"),
    (lambda d: d["bombs"][0].pop("owner"), "lacks key 'owner'"),
    (lambda d: d["flames"][0].__setitem__("life", 3), r"flames\[0\].life = 3"),
    (lambda d: d["flames"][0].__setitem__("life", -1), "life = -1"),
    (lambda d: d["flames"][0].pop("position"), "lacks key 'position'"),
    (lambda d: d["flames"][0].__setitem__("owners", [2]), r"flames\[0\].owners entry = 2"),
    (lambda d: d["flames"][0].__setitem__("owners", [1, 1]), "names agent 1 twice"),
    (lambda d: d["flames"][0].__setitem__("owners", 1), r"flames\[0\].owners must be a list"),
    (lambda d: d["items"].append([[7, 7], 6]), "under 0, not wood or flames"),
    (lambda d: d["items"].append([[5, 5], 3]), "not a power-up"),
    (lambda d: d["items"].append([[5, 5], 6]), "two hidden items"),
    (lambda d: d["items"].append([[5, 5]]), r"must be \[\[row, col\], code\]"),
    (lambda d: d["items"].append([5, 5]), r"items\[2\]: position must be \[row, col\]"),
    (lambda d: d["board"][7].__setitem__(7, 3), "bomb list lacks"),
    (lambda d: d["board"][7].__setitem__(7, 4), "flame list lacks"),
    (lambda d: d["board"][7].__setitem__(7, 10), "not that living agent's cell"),
    (lambda d: d["board"][6].__setitem__(6, 0), "agent 1 at"),
    (lambda d: d["bombs"].append(dict(d["bombs"][2])), "two bombs"),
]


@pytest.mark.parametrize("mutate,message", MALFORMED)
def test_malformed_state_json_is_refused_with_a_clear_message(mutate, message):
    with pytest.raises(StateFormatError, match=message):
        state_from_dict(_bad(mutate))


@pytest.mark.parametrize("value", [None, [], "state", 3])
def test_a_non_object_is_refused(value):
    with pytest.raises(StateFormatError, match="must be an object"):
        state_from_dict(value)


def test_an_explicit_config_must_fit_the_board():
    d = state_to_dict(_busy_state())
    with pytest.raises(StateFormatError, match="board size 11"):
        state_from_dict(d, config="ffa")
    with pytest.raises(StateFormatError, match="unknown game config"):
        state_from_dict(d, config="nonesuch")


# --- the reference's saved state ---------------------------------------------------------


def _reference_info(**overrides) -> dict:
    """A 1v1 state as the reference's ``get_json_info()`` writes it: every value a JSON
    string; agents with ``agent_id``/``is_alive`` (listed here out of id order), bombs with
    ``bomber_id`` and a ``moving_direction`` that is null or an action."""
    board = [[0] * 8 for _ in range(8)]
    board[1][1], board[6][6], board[1][3], board[4][4], board[2][6] = 10, 11, 3, 3, 2
    board[5][5] = 4
    info = {
        "board_size": 8,
        "step_count": 41,
        "board": board,
        "agents": [
            {"agent_id": 1, "is_alive": True, "position": [6, 6], "ammo": 0,
             "blast_strength": 2, "can_kick": True},
            {"agent_id": 0, "is_alive": True, "position": [1, 1], "ammo": 1,
             "blast_strength": 3, "can_kick": False},
        ],
        "bombs": [
            {"position": [1, 3], "bomber_id": 0, "life": 1, "blast_strength": 3,
             "moving_direction": None},
            {"position": [4, 4], "bomber_id": 1, "life": 6, "blast_strength": 2,
             "moving_direction": 2},
        ],
        "flames": [{"position": [5, 5], "life": 0}],
        "items": [[[2, 6], 7], [[5, 5], 6]],
    }
    info.update(overrides)
    return {k: json.dumps(v) for k, v in info.items()}


def test_the_reference_saved_state_loads_and_steps():
    s = state_from_reference_json(_reference_info())
    assert s.config.name == "OneVsOne-v0" and s.step_count == 41
    assert [(a.id, pos(s, a.id), a.ammo, a.blast_strength, a.can_kick) for a in s.agents] == [
        (0, (1, 1), 1, 3, False), (1, (6, 6), 0, 2, True)]
    assert bombs_rc(s) == [((1, 3), 1, 3, 0, 0), ((4, 4), 6, 2, DOWN, 1)]
    assert flames_rc(s) == [((5, 5), 0)]
    assert s.items == ((s.cell(2, 6), 7), (s.cell(5, 5), 6))
    r = env.step(s, [STOP, STOP])
    # The still bomb at (1,3) explodes (strength 3: two cells each way) and kills its owner at
    # (1,1); the moving bomb slides down; the dying flame reveals the extra-bomb at (5,5).
    assert r.state.step_count == 42
    assert r.info["deaths"] == {0: [0]} and r.done and r.rewards == [-1, 1]
    assert bombs_rc(r.state) == [((5, 4), 5, 2, DOWN, 1)]
    assert r.state.at(5, 5) == 6 and r.state.items == ((s.cell(2, 6), 7),)
    assert sorted(p for p, _ in flames_rc(r.state)) == [
        (0, 3), (1, 1), (1, 2), (1, 3), (1, 4), (1, 5), (2, 3), (3, 3)]
    assert r.state.agents[0].ammo == 2


def test_the_reference_loader_accepts_decoded_values_and_picks_ffa_for_four_agents():
    decoded = {k: json.loads(v) for k, v in _reference_info().items()}
    assert state_from_reference_json(decoded) == state_from_reference_json(_reference_info())
    s = env.new_game("ffa", 2)
    n = 11
    info = {"board_size": n, "step_count": 0, "board": s.board_rows(),
            "agents": [{"agent_id": a.id, "is_alive": a.alive, "position": list(s.rc(a.position)),
                        "ammo": a.ammo, "blast_strength": a.blast_strength,
                        "can_kick": a.can_kick} for a in s.agents],
            "bombs": [], "flames": [],
            "items": [[list(s.rc(c)), code] for c, code in s.items]}
    loaded = state_from_reference_json({k: json.dumps(v) for k, v in info.items()})
    assert loaded == s and loaded.config.name == "ffa"
    assert state_from_reference_json(info, config="team").config.name == "team"


@pytest.mark.parametrize("overrides,message", [
    ({"agents": [{"agent_id": 0, "position": [1, 1]}]}, "lacks key 'is_alive'"),
    ({"bombs": [{"position": [1, 3], "life": 1, "blast_strength": 3}]}, "lacks key 'bomber_id'"),
    ({"board_size": 11}, "board_size 11 disagrees"),
])
def test_a_malformed_reference_state_is_refused(overrides, message):
    with pytest.raises(StateFormatError, match=message):
        state_from_reference_json(_reference_info(**overrides))


def test_a_reference_value_that_is_not_json_is_refused():
    info = _reference_info()
    info["bombs"] = "[{'position': oops"
    with pytest.raises(StateFormatError, match="'bombs' is not valid JSON"):
        state_from_reference_json(info)
    with pytest.raises(StateFormatError, match="must be an object"):
        state_from_reference_json([info])


# --- is_consistent -----------------------------------------------------------------------


def test_is_consistent_names_each_disagreement():
    s = make_state("""
        . . . .
        . 0 b .
        . * . .
        . . + 1
    """, bombs=[bomb(1, 2)], items={(3, 2): "e"})
    assert is_consistent(s) == []
    board = bytearray(s.board)

    def with_board(cell, code):
        b = bytearray(board)
        b[cell] = code
        return s.replace(board=bytes(b))

    assert is_consistent(with_board(s.cell(1, 1), 0)) == [
        "agent 0 at (1, 1) but board shows 0"]
    assert is_consistent(with_board(s.cell(0, 0), 3)) == [
        "board shows a bomb at (0, 0) that the bomb list lacks"]
    assert is_consistent(with_board(s.cell(0, 0), 4)) == [
        "board shows flames at (0, 0) that the flame list lacks"]
    assert is_consistent(with_board(s.cell(0, 0), 11)) == [
        "board shows agent 1 at (0, 0), which is not that living agent's cell"]
    assert is_consistent(with_board(s.cell(3, 2), 0)) == [
        "hidden item 6 at (3, 2) lies under 0, not wood or flames"]
    moved = s.replace(agents=(s.agents[0], s.agents[1]._replace(position=s.cell(1, 1))))
    assert "agents 0 and 1 share (1, 1)" in is_consistent(moved)
    twice = s.replace(bombs=s.bombs * 2)
    assert is_consistent(twice) == ["two bombs at (1, 2)"]
    dead = s.replace(agents=(s.agents[0]._replace(alive=False), s.agents[1]))
    assert is_consistent(dead) == [
        "board shows agent 0 at (1, 1), which is not that living agent's cell"]


def test_a_state_loaded_from_json_is_never_inconsistent():
    d = state_to_dict(_busy_state())
    bad = copy.deepcopy(d)
    bad["flames"] = bad["flames"][1:2]   # (3,3) still drawn as flames
    with pytest.raises(StateFormatError, match=r"inconsistent state.*flames at \(3, 3\)"):
        state_from_dict(bad)


def test_states_that_differ_only_in_their_config_are_not_equal():
    import dataclasses

    import env
    s = env.new_game("mini", 0)
    longer = s.replace(config=dataclasses.replace(s.config, max_steps=900))
    assert s != longer
    assert s == s.clone() and hash(s) == hash(s.clone())
    assert env.state_from_dict(env.state_to_dict(longer)) == longer
