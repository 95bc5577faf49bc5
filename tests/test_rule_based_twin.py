"""The compiled rule-based agent (`env.compiled.rule_based`, ``rule-based``) against the
readable reference (`env.agents.rule_based`, ``rule-based-py``): the same action on every
state of hundreds of real games, from the observation dict and from the packed state."""
from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np
import pytest

from env.agents import Agent, make_agent
from env.agents.rule_based import RuleBasedAgent, SplitMix64, stream_seed
from env.board import new_game
from env.config import get_config
from env.constants import DOWN, FOG, LEFT, RIGHT, UP
from env.compiled.kernel import pack
from env.agents.compiled_rule_based import CompiledRuleBasedAgent
from env.compiled.rule_based import MEM_LEN, MEM_RNG, _draw, safe_packed
from env.agents.safety import safe_actions
from env.observe import observe
from env.replays.replay import record_game
from env.rules import step
from env.state import State

from boards import bomb, make_state

OPPONENTS = ("random", "static", "safe-random", "rule-based-py")
CONFIGS = ("mini", "OneVsOne-v0", "ffa", "team")
GAMES_PER_CONFIG = 50
STEPS_PER_GAME = 120


class Kicker(Agent):
    """Walks into a bomb next to it (a kick, when it can kick), otherwise plays at random:
    an opponent that keeps sliding bombs on the board."""

    def act(self, observation, state=None):
        r, c = (int(x) for x in observation["position"])
        strength = observation["bomb_blast_strength"]
        n = strength.shape[0]
        for action, (dr, dc) in ((UP, (-1, 0)), (DOWN, (1, 0)), (LEFT, (0, -1)),
                                 (RIGHT, (0, 1))):
            if 0 <= r + dr < n and 0 <= c + dc < n and strength[r + dr, c + dc]:
                return action
        return int(self.rng.integers(5))  # never bombs: it lives longer, kicking more


def _twins(seed: int, agent_id: int, config, wariness: int):
    """The reference, the compiled agent on dicts and the compiled agent on packed states,
    all three from one seed."""
    agents = (RuleBasedAgent(seed, wariness=wariness),
              CompiledRuleBasedAgent(seed, wariness=wariness),
              CompiledRuleBasedAgent(seed, wariness=wariness))
    for a in agents:
        a.init_agent(agent_id, config)
        a.reset()
    return agents


def _play_and_compare(name: str, game: int, seen: Counter) -> list[str]:
    """One game: the rule-based seats run all three agents side by side (the reference's
    action is played), the other seats an opponent drawn by game; returns the mismatches."""
    cfg = dataclasses.replace(get_config(name), max_steps=STEPS_PER_GAME)
    state = new_game(cfg, 1000 + game)
    if game % 2:
        # Every agent can kick from the start, so that sliding bombs are common.
        state = State(cfg, 0, state.board, tuple(a._replace(can_kick=True) for a in state.agents),
                      state.bombs, state.flames, state.items)
    opponent = OPPONENTS[game // 2 % len(OPPONENTS)]
    # Seats 0 and 2 (and in two-player games seat 0, or both every sixth game) are twins;
    # in every other game the odd seats kick.
    twin_seats = {0, 2} if cfg.num_agents == 4 else ({0, 1} if game % 6 == 0 else {0})
    wariness = (2, 0, 3)[game % 3]
    seats = {}
    for i in range(cfg.num_agents):
        if i in twin_seats:
            seats[i] = _twins(game * 10 + i, i, cfg, wariness)
        else:
            agent = (Kicker(game * 10 + i) if game % 2 and i % 2 else
                     make_agent(opponent, seed=game * 10 + i))
            agent.init_agent(i, cfg)
            agent.reset()
            seats[i] = agent
    problems = []
    while True:
        packed = pack(state)
        actions = [0] * cfg.num_agents
        for ag in state.agents:
            if not ag.alive:
                continue
            obs = observe(state, ag.id)
            if isinstance(seats[ag.id], tuple):
                ref, on_dict, on_packed = seats[ag.id]
                a = ref.act(obs)
                b, c = on_dict.act(obs), on_packed.act_packed(packed)
                seen["states"] += 1
                directions = obs["bomb_moving_direction"]
                seen["kicked bomb in view"] += bool(directions.any())
                seen["two or more bombs in view"] += int(np.count_nonzero(
                    obs["bomb_blast_strength"])) >= 2
                seen["fog"] += bool((obs["board"] == FOG).any())
                seen[f"action {a}"] += 1
                if not a == b == c:
                    problems.append(f"{name} game {game} step {state.step_count} agent {ag.id}:"
                                    f" reference {a}, compiled on dict {b}, on packed {c}")
                # The search's ``safe`` rollouts use the compiled action filter.
                want = safe_actions(obs)
                cfg_, nb, masks, ints, bits = on_packed.packed_args
                view = -1 if cfg.view_size is None else cfg.view_size
                got = safe_packed(cfg_, nb, masks, packed, ag.id, view, ints, bits)
                if [bool(got >> k & 1) for k in range(6)] != want.tolist():
                    problems.append(f"{name} game {game} step {state.step_count} agent {ag.id}:"
                                    f" safe actions {want.tolist()}, compiled {got:06b}")
                actions[ag.id] = a
            else:
                actions[ag.id] = int(seats[ag.id].act(obs))
        result = step(state, actions)
        state = result.state
        if result.done:
            seen["games"] += 1
            return problems


def test_same_action_on_every_state_of_200_games():
    seen: Counter = Counter()
    problems = []
    for name in CONFIGS:
        for game in range(GAMES_PER_CONFIG):
            problems += _play_and_compare(name, game, seen)
    print(dict(seen))
    assert not problems, f"{len(problems)} mismatches, first: {problems[:5]}"
    assert seen["games"] >= 200 and seen["states"] >= 20_000, seen
    # The games reach what makes the check hard: kicked (sliding) bombs, several bombs at
    # once (chains), partial views, and every action.
    assert seen["kicked bomb in view"] >= 100, seen
    assert seen["two or more bombs in view"] >= 2_000, seen
    assert seen["fog"] >= 5_000, seen
    assert all(seen[f"action {a}"] >= 50 for a in range(6)), seen


@pytest.mark.parametrize("config", ["mini", "team"])
def test_recorded_games_agree(config):
    # The same seed, one replay with the compiled agent and one with the reference.
    seats = get_config(config).num_agents
    compiled = record_game(config, ["rule-based", "static", "rule-based:0", "random"][:seats],
                           seed=11)
    readable = record_game(config, ["rule-based-py", "static", "rule-based-py:0",
                                    "random"][:seats], seed=11)
    assert compiled.actions == readable.actions
    assert len(compiled.actions) > 20


def test_both_streams_draw_the_same_numbers():
    rng = np.random.default_rng(5)
    first = stream_seed(rng)
    py = SplitMix64(first)
    mem = np.zeros(MEM_LEN, dtype=np.int64)
    mem[MEM_RNG] = first
    # The state passes 2**63 within a few draws: the int64 slot must wrap like uint64.
    assert [py.draw() for _ in range(1000)] == [int(_draw(mem)) for _ in range(1000)]


def test_a_packed_state_is_read_as_the_observation_shows_it():
    # In the team game the bomb outside agent 0's view window stays unknown: the packed path
    # must not see it either (it would flee from it).
    s = make_state("""
        0 . . . . . . . . . .
        . . . . . . . . . . .
        . . . . . . . . . . .
        . . . . . . . . . . .
        . . . . . . . . . . .
        . . . . . . . . . . 1
        . . . . . . . . . . .
        . . . . . . . . . . .
        . . . . . . . . . . .
        . . . . . . . . . . 3
        . . . . . . . . . 2 b
    """, config="team", bombs=[bomb(10, 10, life=3, strength=10)])
    for seed in range(5):
        ref, on_dict, on_packed = _twins(seed, 0, s.config, 2)
        obs = observe(s, 0)
        assert ref.act(obs) == on_dict.act(obs) == on_packed.act_packed(pack(s))


def test_refuses_an_observation_with_an_impossible_bomb():
    s = new_game(get_config("mini"), 3)
    obs = observe(s, 0)
    obs["bomb_blast_strength"][3, 3] = 2
    obs["bomb_life"][3, 3] = 40
    agent = make_agent("rule-based", seed=1)
    agent.init_agent(0, s.config)
    with pytest.raises(ValueError, match="bomb life"):
        agent.act(obs)


def test_specs_and_wariness():
    assert type(make_agent("rule-based")).__name__ == "CompiledRuleBasedAgent"
    assert type(make_agent("rule-based-py:1")).__name__ == "RuleBasedAgent"
    assert make_agent("rule-based:3").wariness == 3
    with pytest.raises(ValueError, match="wariness"):
        make_agent("rule-based:x")
    with pytest.raises(ValueError, match="wariness"):
        make_agent("rule-based:-1")
