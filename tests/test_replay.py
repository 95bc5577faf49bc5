"""Recording, saving, loading (with validation) and exact, digest-checked replay; and the
``pi-a3c record`` / ``pi-a3c replay`` commands."""
from __future__ import annotations

import copy
import json

import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import env
from cli import main
from env.agents import Agent, RandomAgent, StaticAgent
from env.ascii import text_to_board
from env.observe import observe
from env.replays.replay import (FORMAT, Replay, ReplayDivergence, ReplayError, agent_seed, check,
                        describe_result, from_actions, game_events, load, record_game,
                        replay, state_digest)


@pytest.fixture(scope="module")
def ffa_replay() -> Replay:
    return record_game("ffa", ["random"] * 4, seed=1)


def test_record_plays_the_game_that_step_plays(ffa_replay):
    # The same game by hand: same board, same agent seeds, observations, dead agents Stop.
    state = env.new_game("ffa", 1)
    agents = [RandomAgent(agent_seed(1, i)) for i in range(4)]
    for i, a in enumerate(agents):
        a.init_agent(i, state.config)
    done, n = False, 0
    while not done:
        joint = [a.act(observe(state, i)) if state.agents[i].alive else 0
                 for i, a in enumerate(agents)]
        assert tuple(joint) == ffa_replay.actions[n]
        state, rewards, done, info = env.step(state, joint)
        assert state_digest(state) == ffa_replay.digests[n]
        n += 1
    assert n == len(ffa_replay.actions) == ffa_replay.result["steps"]
    assert ffa_replay.result["rewards"] == rewards
    assert ffa_replay.result["result"] == env.Result(info["result"]).name
    assert ffa_replay.result["done"] is True


def test_dead_agents_send_stop_and_deaths_are_recorded(ffa_replay):
    deaths = ffa_replay.result["deaths"]
    assert len(deaths) == 3  # one winner in a finished FFA game
    for agent_id, death in deaths.items():
        after = ffa_replay.actions[death["step"]:]
        assert all(joint[int(agent_id)] == 0 for joint in after)
        assert all(0 <= owner < 4 for owner in death["by"])


def test_replay_yields_every_state_and_verifies(ffa_replay):
    states = list(replay(ffa_replay))
    assert len(states) == len(ffa_replay.actions) + 1
    assert states[0] == env.new_game("ffa", 1)
    assert [s.step_count for s in states] == list(range(len(states)))
    assert [state_digest(s) for s in states[1:]] == list(ffa_replay.digests)
    assert env.outcome(states[-1])[0]
    result = check(ffa_replay)
    assert result.ok and result.matched == result.total == len(ffa_replay.actions)


def test_recording_is_deterministic_and_seeded():
    a = record_game("mini", ["random", "random"], seed=5)
    b = record_game("mini", ["random", "random"], seed=5)
    c = record_game("mini", ["random", "random"], seed=6)
    assert a.to_json() == b.to_json()
    assert a.actions != c.actions
    assert a.metadata == {"agents": ["random", "random"], "seed": 5,
                          "agent_seeds": [agent_seed(5, 0), agent_seed(5, 1)]}
    assert agent_seed(5, 0) != agent_seed(5, 1)


def test_save_load_round_trip(tmp_path, ffa_replay):
    path = tmp_path / "game.json"
    ffa_replay.save(path)
    loaded = load(path)
    assert loaded == ffa_replay
    assert Replay.load(path) == ffa_replay
    assert json.loads(path.read_text())["format"] == FORMAT
    # One action and one digest per line keeps a rule change readable in a diff.
    assert path.read_text().count("\n") > 2 * len(ffa_replay.actions)


def test_hand_built_start_and_short_step_limit(tmp_path):
    board, n = text_to_board("""
        0 . . . . . . .
        . . . . . . . .
        . . + + + + . .
        . . + # # + . .
        . . + # # + . .
        . . + + + + . .
        . . . . . . . .
        . . . . . . . 1
    """)
    cfg = env.get_config("mini")
    start = env.State(cfg, 0, board, (env.AgentState(0, 0, True, 3, 2, True),
                                      env.AgentState(1, 63, True, 1, 2, False)))
    rep = record_game("mini", [StaticAgent(), StaticAgent()], seed=0, initial_state=start,
                      max_steps=6)
    assert rep.result["result"] == "Tie" and rep.result["steps"] == 6
    assert rep.initial_state["max_steps"] == 6 and rep.metadata["start"] == "hand-built"
    assert rep.metadata["agents"] == ["static", "static"]
    path = tmp_path / "short.json"
    rep.save(path)
    states = list(replay(load(path)))
    assert states[0].agents[0].can_kick and states[0].agents[0].ammo == 3
    assert states[-1].config.max_steps == 6 and states[-1].step_count == 6


def test_agents_that_want_the_state_get_it():
    seen = []

    class StateReader(Agent):
        name = "state_reader"
        wants_state = True

        def act(self, observation, state=None):
            assert state is not None and state.step_count == observation["step_count"]
            seen.append(state)
            return 0

    rep = record_game("mini", [StateReader(), "static"], seed=0, max_steps=4)
    assert len(seen) == 4 and seen == list(replay(rep))[:-1]


def test_record_refuses_bad_arguments():
    with pytest.raises(ValueError, match="2 agents"):
        record_game("mini", ["random"], seed=0)
    with pytest.raises(ValueError, match="unknown agent"):
        record_game("mini", ["random", "nobody"], seed=0)
    with pytest.raises(ValueError, match="not mini"):
        record_game("mini", ["static", "static"], seed=0,
                    initial_state=env.new_game("OneVsOne-v0", 0))

    class Wrong(Agent):
        def act(self, observation, state=None):
            return 7

    with pytest.raises(ValueError, match="not an action"):
        record_game("mini", [Wrong(), "static"], seed=0)


# ----------------------------------------------------------------------------------------
# Divergence


def _edited(rep: Replay, **changes) -> Replay:
    d = copy.deepcopy(rep.to_dict())
    d.update(changes)
    return Replay.from_dict(d)


def test_a_changed_action_is_caught_at_its_step(ffa_replay):
    actions = [list(a) for a in ffa_replay.actions]
    k = 4
    actions[k][0] = (actions[k][0] + 1) % 6
    bad = _edited(ffa_replay, actions=actions)
    with pytest.raises(ReplayDivergence) as e:
        list(replay(bad))
    assert e.value.step == k + 1 and e.value.state.step_count == k + 1
    assert f"step {k + 1}" in str(e.value) and ffa_replay.digests[k] in str(e.value)
    result = check(bad)
    assert not result.ok and result.matched == k and len(result.states) == k + 1
    # Without verification the edited game simply plays out.
    assert len(list(replay(bad, verify=False))) == len(actions) + 1


def test_a_changed_digest_or_result_is_caught(ffa_replay):
    digests = list(ffa_replay.digests)
    digests[-1] = "0" * 16
    with pytest.raises(ReplayDivergence, match=f"step {len(digests)}"):
        list(replay(_edited(ffa_replay, digests=digests)))
    result = dict(ffa_replay.result, rewards=[0, 0, 0, 0])
    with pytest.raises(ReplayDivergence, match="final result") as e:
        list(replay(_edited(ffa_replay, result=result)))
    assert e.value.step is None


def test_actions_after_the_end_are_caught(ffa_replay):
    actions = [list(a) for a in ffa_replay.actions] + [[0, 0, 0, 0]]
    digests = list(ffa_replay.digests) + ["0" * 16]
    result = dict(ffa_replay.result, steps=len(actions))
    with pytest.raises(ReplayDivergence, match="ended at step"):
        list(replay(_edited(ffa_replay, actions=actions, digests=digests, result=result)))


# ----------------------------------------------------------------------------------------
# Validation of files


def _mutations():
    def drop(key):
        return lambda d: d.pop(key)

    def put(path, value):
        def f(d):
            target = d
            for k in path[:-1]:
                target = target[k]
            target[path[-1]] = value
        return f

    return [
        ("format", put(["format"], "something-else"), "not a replay"),
        ("newer", put(["version"], 99), "newer"),
        ("version", put(["version"], "1"), "version"),
        ("missing", drop("digests"), "lacks digests"),
        ("config", put(["config"], "chess"), "unknown game config"),
        ("config type", put(["config"], 3), "config name"),
        ("other config", put(["config"], "OneVsOne-v0"), "is a mini game"),
        ("initial", put(["initial_state"], {"board": []}), "initial_state"),
        ("initial key", drop_nested(["initial_state", "agents"]), "initial_state"),
        ("action length", put(["actions", 0], [0]), r"actions\[0\]"),
        ("action range", put(["actions", 1], [0, 6]), r"actions\[1\]"),
        ("action bool", put(["actions", 1], [True, 0]), r"actions\[1\]"),
        ("actions type", put(["actions"], "0505"), "list of joint actions"),
        ("digest count", lambda d: d["digests"].pop(), "one digest per action"),
        ("digest hex", put(["digests", 0], "xyz"), "hex digits"),
        ("result name", put(["result", "result"], "Victory"), "result.result"),
        ("winners", put(["result", "winners"], [7]), "winners"),
        ("rewards", put(["result", "rewards"], [1]), "rewards"),
        ("done", put(["result", "done"], "yes"), "done"),
        ("steps", put(["result", "steps"], 3), "steps"),
        ("deaths", put(["result", "deaths"], {"0": 5}), "deaths"),
        ("metadata", put(["metadata"], []), "metadata"),
    ]


def drop_nested(path):
    def f(d):
        target = d
        for k in path[:-1]:
            target = target[k]
        target.pop(path[-1])
    return f


@pytest.fixture(scope="module")
def mini_dict() -> dict:
    return record_game("mini", ["random", "random"], seed=3).to_dict()


@pytest.mark.parametrize("name,mutate,message", _mutations(), ids=[m[0] for m in _mutations()])
def test_load_explains_what_is_wrong(tmp_path, mini_dict, name, mutate, message):
    d = copy.deepcopy(mini_dict)
    mutate(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(ReplayError, match=message) as e:
        load(path)
    assert str(path) in str(e.value)


def test_load_refuses_unreadable_files(tmp_path):
    with pytest.raises(ReplayError, match="cannot read"):
        load(tmp_path / "missing.json")
    (tmp_path / "t.json").write_text("{not json")
    with pytest.raises(ReplayError, match="not JSON"):
        load(tmp_path / "t.json")
    (tmp_path / "l.json").write_text("[1, 2]")
    with pytest.raises(ReplayError, match="JSON object"):
        load(tmp_path / "l.json")
    (tmp_path / "b.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ReplayError, match="cannot read"):
        load(tmp_path / "b.json")


def test_describe_result():
    rep = record_game("team", ["random"] * 4, seed=0)
    text = describe_result(rep)
    assert text.startswith("team: ") and f"after {rep.result['steps']} steps" in text
    if rep.result["result"] == "Win":
        assert "for agents " in text


# ----------------------------------------------------------------------------------------
# CLI


def test_cli_record_then_replay_with_gif_and_pngs(tmp_path):
    runner = CliRunner()
    out = tmp_path / "r.json"
    res = runner.invoke(main, ["record", "--config", "mini", "--agents", "random,static",
                               "--seed", "0", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "saved" in res.output and out.exists()
    rep = load(out)
    assert rep == record_game("mini", ["random", "static"], seed=0)
    gif, pngs = tmp_path / "r.gif", tmp_path / "frames"
    res = runner.invoke(main, ["replay", str(out), "--gif", str(gif), "--png-dir", str(pngs),
                               "--fps", "4", "--cell-px", "8"])
    assert res.exit_code == 0, res.output
    n = len(rep.actions)
    assert f"digests: all {n} matched" in res.output
    assert describe_result(rep) in res.output
    assert gif.read_bytes()[:6] == b"GIF89a"
    assert len(list(pngs.glob("step_*.png"))) == n + 1


def test_cli_replay_render_and_divergence(tmp_path):
    runner = CliRunner()
    rep = record_game("mini", ["random", "random"], seed=2)
    path = tmp_path / "r.json"
    rep.save(path)
    res = runner.invoke(main, ["replay", str(path), "--render", "--delay", "0"])
    assert res.exit_code == 0, res.output
    assert res.output.count("step ") >= len(rep.actions) + 1
    d = rep.to_dict()
    d["actions"][0] = [(d["actions"][0][0] + 1) % 6, d["actions"][0][1]]
    path.write_text(json.dumps(d))
    res = runner.invoke(main, ["replay", str(path)])
    assert res.exit_code == 1
    assert f"digests: 0 of {len(rep.actions)} matched" in res.output


def test_cli_errors_are_messages(tmp_path):
    runner = CliRunner()
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    res = runner.invoke(main, ["replay", str(bad)])
    assert res.exit_code != 0 and "not a replay" in res.output
    res = runner.invoke(main, ["record", "--agents", "random", "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "2 agents" in res.output


def test_digest_depends_on_the_whole_state():
    s = env.new_game("mini", 0)
    moved = s.replace(step_count=1)
    assert state_digest(s) == state_digest(s.clone())
    assert state_digest(s) != state_digest(moved)
    a = s.agents[0]
    assert state_digest(s) != state_digest(
        s.replace(agents=(a._replace(ammo=a.ammo + 1),) + s.agents[1:]))
    assert len(state_digest(s)) == 16 and int(state_digest(s), 16) >= 0


def test_game_events_counts_a_kick_a_chain_wood_and_a_pickup():
    board, _ = text_to_board("""
        0 b . . . . . .
        . . . . . . . .
        . . . . . . . .
        . . . b b + . .
        . . . . . . . .
        . . . . . . . .
        . . . . . . e 1
        . . . . . . . .
    """)
    s0 = env.State(env.get_config("mini"), 0, board,
                   (env.AgentState(0, 0, True, 1, 2, True),
                    env.AgentState(1, 55, True, 1, 2, False)),
                   (env.Bomb(1, 5, 2, 0, 1), env.Bomb(27, 1, 2, 0, 0), env.Bomb(28, 6, 2, 0, 0)))
    # Agent 0 kicks the bomb to its right; agent 1 steps onto the extra bomb. The bomb at
    # (3,3) goes off and sets off (3,4), whose blast breaks the wood at (3,5).
    s1 = env.step(s0, [env.Action.Right, env.Action.Left]).state
    s2 = env.step(s1, [env.Action.Stop, env.Action.Bomb]).state
    assert game_events([s0, s1]) == {
        "bombs_laid": 0, "explosions": 2, "chain_explosions": 1, "kicks": 1,
        "wood_destroyed": 1, "pickups_extra_bomb": 1, "pickups_incr_range": 0,
        "pickups_kick": 0, "deaths": 0}
    events = game_events([s0, s1, s2])
    assert events["bombs_laid"] == 1 and events["kicks"] == 1  # a rolling bomb is no new kick
    assert game_events([s0]) == dict.fromkeys(events, 0)


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 20) | st.text(max_size=4),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=3), inner,
                                                                max_size=3),
    max_leaves=6)


def _paths(value, prefix=()):
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value[:3]):
            yield from _paths(v, prefix + (i,))


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_load_of_a_corrupted_file_fails_only_with_replay_error(tmp_path, mini_dict, data):
    d = copy.deepcopy(mini_dict)
    paths = [p for p in _paths(d) if p]
    path = data.draw(st.sampled_from(paths))
    target = d
    for k in path[:-1]:
        target = target[k]
    target[path[-1]] = data.draw(_json_values)
    file = tmp_path / "fuzzed.json"
    file.write_text(json.dumps(d))
    try:
        rep = load(file)
    except ReplayError:
        return
    # Whatever loads must replay without crashing (it may well diverge).
    check(rep)


def test_load_refuses_an_inconsistent_initial_state(tmp_path, mini_dict):
    d = copy.deepcopy(mini_dict)
    d["initial_state"]["agents"][0]["position"] = [3, 3]
    (tmp_path / "i.json").write_text(json.dumps(d))
    with pytest.raises(ReplayError, match="inconsistent"):
        load(tmp_path / "i.json")


def test_from_actions_of_an_unfinished_game(tmp_path):
    start = env.new_game("team", 4)
    rep = from_actions(start, [[0, 1, 2, 3], [5, 0, 0, 0]], {"source": "test"})
    assert rep.result["done"] is False and rep.result["result"] == "Incomplete"
    assert rep.metadata == {"source": "test"}
    rep.save(tmp_path / "part.json")
    assert check(load(tmp_path / "part.json")).ok
    with pytest.raises(ValueError, match="ended at step"):
        done = record_game("mini", ["static", "static"], seed=0, max_steps=3)
        from_actions(done.start(), list(done.actions) + [[0, 0]])


def test_from_actions_of_a_game_played_by_env_play():
    from env.play import play_game
    agents = [RandomAgent(10 + i) for i in range(4)]
    record = play_game("ffa", agents, seed=7)
    rep = from_actions(env.new_game("ffa", 7), record.actions)
    assert rep.result["steps"] == record.steps
    assert rep.result["result"] == env.Result(record.result).name
    assert rep.result.get("winners", []) == record.winners
    assert rep.result["rewards"] == record.rewards
    assert {int(a): d["by"] for a, d in rep.result["deaths"].items()} == record.deaths
    assert check(rep).ok


def test_cli_replay_view_of_draws_that_agents_fog(tmp_path):
    from env.replays.render import encode_png, render_rgb
    rep = record_game("team", ["random"] * 4, seed=0, max_steps=3)
    path = tmp_path / "team.json"
    rep.save(path)
    res = CliRunner().invoke(main, ["replay", str(path), "--view-of", "2", "--png-dir",
                                    str(tmp_path / "v"), "--cell-px", "4"])
    assert res.exit_code == 0, res.output
    last = list(replay(rep))[-1]
    assert (tmp_path / "v" / "step_0003.png").read_bytes() == encode_png(
        render_rgb(last, 4, view_of=2))
    assert encode_png(render_rgb(last, 4, view_of=2)) != encode_png(render_rgb(last, 4))
