"""Replays: a game saved as its initial state and joint actions, replayed exactly.

A replay file is JSON::

    {"format": "pi-a3c-replay", "version": 2, "config": "mini",
     "initial_state": {...state JSON (env.state_to_dict)...},
     "actions": [[0, 5], [3, 0], ...],          # one joint action per step
     "digests": ["9f1c0a...", ...],             # state digest after each step
     "result": {"result": "Win", "winners": [0], "rewards": [1, -1], "done": true,
                "steps": 57, "deaths": {"1": {"step": 57, "by": [1], "burned_by": [1]}}},
     "metadata": {"agents": ["random", "static"], "seed": 0, "agent_seeds": [...]}}

The step is deterministic, so the actions are the whole game; the digests (the first 16 hex
digits of the sha256 of each state's canonical JSON) let `replay` prove, step by step, that
today's rules still produce the recorded game, and say where they first differ.

Version 2 digests cover each flame's owners (`Flame.owners`, the state JSON's optional
``owners`` key), which version 1 states did not have; a version 1 replay is checked against
digests of the state JSON without them, so old files still replay and verify.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from typing import Any, Iterator, Sequence

import numpy as np

from ..agents import Agent, joint_action, make_agent
from ..board import new_game
from ..config import GameConfig, get_config
from ..constants import (DEFAULT_BOMB_LIFE, DOWN, EXTRA_BOMB, INCR_RANGE, KICK, LEFT, RIGHT,
                        UP, WOOD, Result)
from ..rules import neighbors, step
from ..state import State, StateFormatError, is_consistent, state_from_dict, state_to_dict

FORMAT = "pi-a3c-replay"
VERSION = 2
DIGEST_CHARS = 16
_HEX = re.compile(f"[0-9a-f]{{{DIGEST_CHARS}}}")
_OPPOSITE = {UP: DOWN, DOWN: UP, LEFT: RIGHT, RIGHT: LEFT}


class ReplayError(ValueError):
    """A replay file that cannot be read or does not describe a game."""


class ReplayDivergence(ReplayError):
    """Replaying the actions did not reproduce the recorded game.

    ``step`` is the step count of the first state that differs (None when only the final
    result differs); ``state`` is the state the rules produced there."""

    def __init__(self, message: str, step: int | None, state: State | None) -> None:
        super().__init__(message)
        self.step = step
        self.state = state


def state_digest(state: State, version: int = VERSION) -> str:
    """Short sha256 of the state's canonical JSON (sorted keys, no spaces), as replay format
    ``version`` defines it (version 1: flames without their owners)."""
    d = state_to_dict(state)
    if version < 2:
        d["flames"] = [{"position": f["position"], "life": f["life"]} for f in d["flames"]]
    text = json.dumps(d, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:DIGEST_CHARS]


@dataclass(frozen=True)
class Replay:
    """One recorded game. Build with `record_game` or `load`; it is a value."""

    config: str
    """Registry name of the game config."""
    initial_state: dict[str, Any]
    """State JSON of the position the game started from."""
    actions: tuple[tuple[int, ...], ...]
    """One joint action (an action per agent, dead ones included) per step."""
    digests: tuple[str, ...]
    """`state_digest` of the state after each step."""
    result: dict[str, Any]
    """``result`` (a `Result` name), ``winners``, ``rewards``, ``done``, ``steps``, ``deaths``
    (agent id as text -> ``{"step", "by", "burned_by"}``: the owners of the blasts of that
    step that covered its cell, and of every flame on it; version 1 has no ``burned_by``)."""
    metadata: dict[str, Any] = field(default_factory=dict)
    """Free-form provenance: agents, seeds."""
    version: int = VERSION
    """The file format version, which decides how `digests` were computed."""

    def start(self) -> State:
        """The initial `State`."""
        return state_from_dict(self.initial_state)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT, "version": self.version, "config": self.config,
            "initial_state": self.initial_state,
            "actions": [list(a) for a in self.actions], "digests": list(self.digests),
            "result": self.result, "metadata": self.metadata,
        }

    def to_json(self) -> str:
        """Pretty enough to diff: one top-level key, one action and one digest per line, so a
        rule change shows as the digests from the first differing step on."""
        d = self.to_dict()
        lines = []
        for key, value in d.items():
            if key in ("actions", "digests") and value:
                body = ",\n".join("    " + json.dumps(v, separators=(",", ":")) for v in value)
                lines.append(f'  "{key}": [\n{body}\n  ]')
            else:
                lines.append(f'  "{key}": ' + json.dumps(value, sort_keys=True,
                                                         separators=(",", ":")))
        return "{\n" + ",\n".join(lines) + "\n}\n"

    def save(self, path: str | os.PathLike) -> None:
        """Write the replay file (see the module docstring)."""
        with open(path, "w", encoding="utf-8") as f:
            f.write(self.to_json())

    @classmethod
    def from_dict(cls, d: Any) -> Replay:
        """Validate a decoded replay file; `ReplayError` says what is wrong."""
        return _validate(d)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Replay:
        return load(path)


def save(replay: Replay, path: str | os.PathLike) -> None:
    """Write ``replay`` to ``path``."""
    replay.save(path)


def load(path: str | os.PathLike) -> Replay:
    """Read and validate a replay file; raises `ReplayError` with the file and the reason."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as e:
        raise ReplayError(f"{path}: cannot read replay: {e}") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ReplayError(f"{path}: not JSON ({e})") from None
    try:
        return _validate(d)
    except ReplayError as e:
        raise ReplayError(f"{path}: {e}") from None


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _validate(d: Any) -> Replay:
    if not isinstance(d, dict):
        raise ReplayError(f"a replay must be a JSON object, got {type(d).__name__}")
    if d.get("format") != FORMAT:
        raise ReplayError(f"not a replay: 'format' is {d.get('format')!r}, expected {FORMAT!r}")
    version = d.get("version")
    if not _is_int(version) or version < 1:
        raise ReplayError(f"bad replay version {version!r}")
    if version > VERSION:
        raise ReplayError(f"replay version {version} is newer than this reader ({VERSION})")
    missing = [k for k in ("config", "initial_state", "actions", "digests", "result")
               if k not in d]
    if missing:
        raise ReplayError(f"replay lacks {', '.join(missing)}")
    try:
        cfg = get_config(d["config"]) if isinstance(d["config"], str) else None
    except ValueError as e:
        raise ReplayError(str(e)) from None
    if cfg is None:
        raise ReplayError(f"'config' must be a config name, got {d['config']!r}")
    try:
        start = state_from_dict(d["initial_state"])
    except (StateFormatError, KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
        detail = f"lacks {e.args[0]!r}" if isinstance(e, KeyError) else str(e)
        raise ReplayError(f"bad initial_state: {detail}") from None
    problems = is_consistent(start)
    if problems:
        raise ReplayError(f"initial_state is inconsistent: {'; '.join(problems)}")
    if start.config.name != cfg.name:
        raise ReplayError(f"initial_state is a {start.config.name} game, replay says {cfg.name}")
    n_agents = len(start.agents)

    actions = d["actions"]
    if not isinstance(actions, list):
        raise ReplayError("'actions' must be a list of joint actions")
    for i, joint in enumerate(actions):
        if (not isinstance(joint, list) or len(joint) != n_agents
                or not all(_is_int(a) and 0 <= a <= 5 for a in joint)):
            raise ReplayError(f"actions[{i}] = {joint!r}: expected {n_agents} actions in 0..5")
    digests = d["digests"]
    if not isinstance(digests, list) or len(digests) != len(actions):
        got = len(digests) if isinstance(digests, list) else type(digests).__name__
        raise ReplayError(f"'digests' must list one digest per action ({len(actions)}), "
                          f"got {got}")
    for i, digest in enumerate(digests):
        if not isinstance(digest, str) or not _HEX.fullmatch(digest):
            raise ReplayError(f"digests[{i}] = {digest!r} is not {DIGEST_CHARS} hex digits")

    result = d["result"]
    if not isinstance(result, dict):
        raise ReplayError("'result' must be an object")
    if not isinstance(result.get("result"), str) or result["result"] not in Result.__members__:
        raise ReplayError(f"result.result {result.get('result')!r} is not one of "
                          f"{', '.join(Result.__members__)}")
    winners, rewards = result.get("winners", []), result.get("rewards")
    if not isinstance(winners, list) or not all(_is_int(w) and 0 <= w < n_agents
                                                for w in winners):
        raise ReplayError(f"result.winners {winners!r} are not agent ids")
    if (not isinstance(rewards, list) or len(rewards) != n_agents
            or not all(_is_int(r) for r in rewards)):
        raise ReplayError(f"result.rewards {rewards!r}: expected {n_agents} integers")
    if not isinstance(result.get("done"), bool):
        raise ReplayError("result.done must be true or false")
    if result.get("steps") != len(actions):
        raise ReplayError(f"result.steps {result.get('steps')!r} disagrees with the "
                          f"{len(actions)} actions")
    deaths = result.get("deaths", {})
    if not isinstance(deaths, dict) or not all(
            isinstance(v, dict) and _is_int(v.get("step")) and isinstance(v.get("by"), list)
            and isinstance(v.get("burned_by", []), list) for v in deaths.values()):
        raise ReplayError(f"result.deaths {deaths!r}: expected id -> {{step, by, burned_by}}")
    metadata = d.get("metadata", {})
    if not isinstance(metadata, dict):
        raise ReplayError("'metadata' must be an object")
    return Replay(cfg.name, d["initial_state"], tuple(tuple(a) for a in actions),
                  tuple(digests), result, metadata, version)


# ----------------------------------------------------------------------------------------
# Recording


def agent_seed(seed: int, index: int) -> int:
    """The seed agent ``index`` gets in a game recorded with ``seed``: an independent stream
    from the board's (numpy's SeedSequence with a spawn key)."""
    return int(np.random.SeedSequence(seed, spawn_key=(index + 1,)).generate_state(1)[0])


def _result(info: dict, rewards: Sequence[int], done: bool, steps: int,
            deaths: dict[str, dict]) -> dict[str, Any]:
    out = {"result": Result(info["result"]).name, "rewards": [int(r) for r in rewards],
           "done": bool(done), "steps": steps, "deaths": deaths}
    if "winners" in info:
        out["winners"] = [int(w) for w in info["winners"]]
    return out


def _note_deaths(deaths: dict[str, dict], info: dict, step_count: int,
                 version: int = VERSION) -> None:
    burned = info.get("burned_by", {})
    for agent_id, owners in info.get("deaths", {}).items():
        entry = {"step": step_count, "by": [int(o) for o in owners]}
        if version >= 2:
            entry["burned_by"] = [int(o) for o in burned.get(agent_id, [])]
        deaths[str(agent_id)] = entry


def record_game(config: str | GameConfig, agents: Sequence[str | Agent],
                seed: int | None = None, *, initial_state: State | None = None,
                max_steps: int | None = None, visits: bool = False) -> Replay:
    """Play one game to its end and return its replay.

    ``agents`` are `Agent` objects or `make_agent` specs (``"random"``, ``"mcts:75"``); a
    spec gets the seed ``agent_seed(seed, index)``. The board comes from
    ``new_game(config, seed)`` unless ``initial_state`` is given (a hand-built position of
    this config). ``max_steps`` shortens the game's step limit. A dead agent is not asked
    to act (it sends Stop), as in the reference. With ``visits`` the metadata keeps, for
    every step, each agent's `Agent.last_visits` of that step's decision (None for an agent
    that did not search or did not act): ``metadata["visits"][step][slot]``, when at least
    one agent searched."""
    cfg = get_config(config)
    if initial_state is not None and initial_state.config.name != cfg.name:
        raise ValueError(f"initial_state is a {initial_state.config.name} game, not {cfg.name}")
    if seed is None:
        # Draw one so that the metadata still says how to regenerate the game.
        seed = int(np.random.SeedSequence().generate_state(1)[0])
    if max_steps is not None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be positive, got {max_steps}")
        cfg = dataclasses.replace(cfg, max_steps=max_steps)
    if initial_state is None:
        state = new_game(cfg, seed)
    else:
        state = initial_state.replace(config=cfg) if max_steps is not None else initial_state
    if len(agents) != len(state.agents):
        raise ValueError(f"{cfg.name} has {len(state.agents)} agents, got {len(agents)}")
    players = [make_agent(a, agent_seed(seed, i)) if isinstance(a, str) else a
               for i, a in enumerate(agents)]
    for i, p in enumerate(players):
        p.init_agent(i, cfg)
        p.reset()
    start = state
    actions = []
    step_visits: list[list[list[int] | None]] = []
    done = False
    rewards: Sequence[int] = ()
    while not done:
        if visits:
            for p in players:
                p.last_visits = None
        joint = joint_action(state, players)
        if visits:
            step_visits.append([None if p.last_visits is None or not a.alive
                                else [int(v) for v in p.last_visits]
                                for p, a in zip(players, state.agents)])
        state, rewards, done, _ = step(state, joint)
        actions.append(joint)
    for i, p in enumerate(players):
        p.episode_end(int(rewards[i]))
    for a, p in zip(agents, players):
        if isinstance(a, str):  # built here, so done here (a given agent is its owner's)
            p.shutdown()
    metadata = {
        "agents": [a if isinstance(a, str) else getattr(p, "name", type(p).__name__)
                   for a, p in zip(agents, players)],
        "seed": seed,
        "agent_seeds": [agent_seed(seed, i) if isinstance(a, str) else None
                        for i, a in enumerate(agents)],
    }
    if initial_state is not None:
        metadata["start"] = "hand-built"
    if any(v is not None for joint in step_visits for v in joint):
        metadata["visits"] = step_visits
    # Stepping the game a second time costs little next to the agents' decisions, and keeps
    # one builder of digests and results.
    return from_actions(start, actions, metadata)


def from_actions(initial: State, actions: Sequence[Sequence[int]],
                 metadata: dict[str, Any] | None = None) -> Replay:
    """The replay of a game played elsewhere (``env.play``, a training worker): its start
    and joint actions; digests and the result are computed here. The game need not be
    over (``result.done`` false, ``Incomplete``); actions after its end are refused."""
    state = initial
    joints, digests = [], []
    deaths: dict[str, dict] = {}
    done, rewards, info = False, [0] * len(state.agents), {"result": Result.Incomplete}
    for i, joint in enumerate(actions):
        if done:
            raise ValueError(f"the game ended at step {state.step_count}; "
                             f"{len(actions) - i} actions remain")
        joint = tuple(int(a) for a in joint)
        state, rewards, done, info = step(state, joint)
        joints.append(joint)
        digests.append(state_digest(state))
        _note_deaths(deaths, info, state.step_count)
    return Replay(initial.config.name, state_to_dict(initial), tuple(joints), tuple(digests),
                  _result(info, rewards, done, len(joints), deaths), dict(metadata or {}))


# ----------------------------------------------------------------------------------------
# Replaying


def replay(rep: Replay, verify: bool = True) -> Iterator[State]:
    """Yield the initial state and the state after each recorded joint action.

    With ``verify`` every state is checked against its digest before it is yielded, and the
    final result against the recorded one; the first difference raises `ReplayDivergence`
    (which carries the step and the state the rules produced)."""
    state = rep.start()
    yield state
    deaths: dict[str, dict] = {}
    done, rewards, info = False, [0] * len(state.agents), {"result": Result.Incomplete}
    for i, joint in enumerate(rep.actions):
        if verify and done:
            raise ReplayDivergence(
                f"the game ended at step {state.step_count}, but the replay has "
                f"{len(rep.actions) - i} more actions", state.step_count, state)
        state, rewards, done, info = step(state, joint)
        _note_deaths(deaths, info, state.step_count, rep.version)
        if verify:
            got = state_digest(state, rep.version)
            if got != rep.digests[i]:
                raise ReplayDivergence(
                    f"step {state.step_count} (action {i + 1} of {len(rep.actions)}, joint "
                    f"action {list(joint)}): state digest {got} differs from the recorded "
                    f"{rep.digests[i]}", state.step_count, state)
        yield state
    if verify:
        got_result = _result(info, rewards, done, len(rep.actions), deaths)
        want = dict(rep.result)
        want.setdefault("deaths", {})
        if got_result != want:
            raise ReplayDivergence(f"final result {got_result} differs from the recorded {want}",
                                   None, state)


@dataclass(frozen=True)
class ReplayCheck:
    """What `check` found: the states reproduced (up to any divergence) and the verdict."""

    states: list[State]
    matched: int
    """Digests that matched before the first divergence (all of them when ``ok``)."""
    total: int
    error: str | None

    @property
    def ok(self) -> bool:
        return self.error is None


def check(rep: Replay) -> ReplayCheck:
    """Replay with verification, keeping every state reproduced; never raises on divergence."""
    states: list[State] = []
    try:
        for s in replay(rep):
            states.append(s)
    except ReplayDivergence as e:
        return ReplayCheck(states, len(states) - 1, len(rep.actions), str(e))
    return ReplayCheck(states, len(states) - 1, len(rep.actions), None)


def game_events(states: Sequence[State]) -> dict[str, int]:
    """Counts of what happened between consecutive states: ``bombs_laid``, ``explosions``,
    ``chain_explosions`` (bombs set off early by another blast), ``kicks`` (a bomb starting
    to move or turning), ``wood_destroyed``, ``pickups_extra_bomb`` / ``_incr_range`` /
    ``_kick``, and ``deaths``. Used to say what a golden replay covers."""
    events = dict.fromkeys(("bombs_laid", "explosions", "chain_explosions", "kicks",
                            "wood_destroyed", "pickups_extra_bomb", "pickups_incr_range",
                            "pickups_kick", "deaths"), 0)
    pickup_key = {EXTRA_BOMB: "pickups_extra_bomb", INCR_RANGE: "pickups_incr_range",
                  KICK: "pickups_kick"}
    for s0, s1 in zip(states, states[1:]):
        nb = neighbors(s1.config.board_size)
        # A bomb showing the full fuse after a step was laid in that step.
        laid = sum(1 for b in s1.bombs if b.life == DEFAULT_BOMB_LIFE)
        survivors = len(s1.bombs) - laid
        events["bombs_laid"] += laid
        events["explosions"] += len(s0.bombs) - survivors
        events["chain_explosions"] += sum(1 for b in s0.bombs if b.life >= 2) - survivors
        before = {b.position: b.moving_direction for b in s0.bombs}
        for b in s1.bombs:
            if b.moving_direction:
                came_from = nb[b.position][_OPPOSITE[b.moving_direction]]
                if came_from in before and before[came_from] != b.moving_direction:
                    events["kicks"] += 1
        events["wood_destroyed"] += sum(1 for c0, c1 in zip(s0.board, s1.board)
                                        if c0 == WOOD and c1 != WOOD)
        for a0, a1 in zip(s0.agents, s1.agents):
            if a1.alive and a1.position != a0.position and s0.board[a1.position] in pickup_key:
                events[pickup_key[s0.board[a1.position]]] += 1
            events["deaths"] += a0.alive and not a1.alive
    return events


def describe_result(rep: Replay) -> str:
    """One line: ``mini: Win for agent 0 after 57 steps (rewards [1, -1])``."""
    r = rep.result
    text = f"{rep.config}: {r['result']}"
    if r.get("winners"):
        text += " for agent" + ("s " if len(r["winners"]) > 1 else " ") + \
            ", ".join(str(w) for w in r["winners"])
    text += f" after {r['steps']} steps (rewards {r['rewards']})"
    if not r["done"]:
        text += ", game not over"
    return text


__all__ = ["DIGEST_CHARS", "FORMAT", "Replay", "ReplayCheck", "ReplayDivergence", "ReplayError",
           "VERSION", "agent_seed", "check", "describe_result", "from_actions", "game_events",
           "load", "record_game", "replay", "save", "state_digest"]
