"""Playing whole games between agents, and match statistics over many games.

Every game is seeded from ``(seed, game index)`` (the board) and ``(seed, game index, slot)``
(each agent's RNG), and agents are built fresh for each game, so a game's outcome depends on
nothing but those numbers: a match split over several processes gives exactly the results of
a serial run.
"""
from __future__ import annotations

import collections
import importlib
import itertools
import multiprocessing
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator, Sequence, TextIO

import numpy as np

from .agents import Agent, joint_action, make_agent
from .ascii import board_to_text
from .board import new_game
from .config import GameConfig, get_config
from .constants import Result
from .rules import StepResult, step
from .state import State

Renderer = Callable[[State, "StepResult | None"], None]
"""Called with the initial state (and None), then after every step with its result."""


@dataclass
class GameRecord:
    """One finished game, seen from every agent slot (slot = agent id)."""

    config: str
    seed: int
    steps: int
    result: Result
    winners: list[int]
    rewards: list[int]
    deaths: dict[int, list[int]] = field(default_factory=dict)
    """Agent id -> owners of the bombs whose blast of that step killed it (empty: it walked
    into or stayed in older flames)."""
    decisions: list[int] = field(default_factory=list)
    think_s: list[float] = field(default_factory=list)
    """CPU seconds each slot spent in ``act`` (CPU time, not wall time: on a shared machine
    the wall clock also counts the time other programs hold the core)."""
    actions: list[tuple[int, ...]] = field(default_factory=list)
    """The joint action of every step, for replays."""
    burned_by: dict[int, list[int]] = field(default_factory=dict)
    """Agent id -> owners of every flame on the cell where it died, old or new."""

    @property
    def suicides(self) -> list[int]:
        """Agents whose death their own earlier bomb caused (the paper's definition): its
        blast, or its flames walked into afterwards."""
        return sorted(a for a, owners in self.burned_by.items() if a in owners)

    @property
    def suicides_blast(self) -> list[int]:
        """Agents killed on the explosion step by a blast of their own bomb (the narrower,
        older count: walking into one's own flames later is not in it)."""
        return sorted(a for a, owners in self.deaths.items() if a in owners)

    def outcome_of(self, slot: int) -> str:
        """``"win"``, ``"tie"`` or ``"loss"`` for one slot."""
        if self.result == Result.Win:
            return "win" if slot in self.winners else "loss"
        return "tie"


def game_seed(seed: int, index: int, slot: int | None = None) -> int:
    """The seed of game ``index`` (``slot`` None) or of the agent in ``slot`` for that game."""
    key = [seed, index] if slot is None else [seed, index, slot + 1]
    return int(np.random.SeedSequence(key).generate_state(1)[0])


def play_game(config: str | GameConfig, agents: Sequence[Agent], seed: int,
              render: Renderer | None = None) -> GameRecord:
    """Play one game to its end. Each agent gets ``init_agent(slot, config)`` and ``reset()``,
    then one observation per step while alive (and ``state=`` if it ``wants_state``)."""
    cfg = get_config(config)
    if len(agents) != cfg.num_agents:
        raise ValueError(f"{cfg.name} needs {cfg.num_agents} agents, got {len(agents)}")
    for slot, agent in enumerate(agents):
        agent.init_agent(slot, cfg)
        agent.reset()
    state = new_game(cfg, seed)
    if render is not None:
        render(state, None)
    k = len(agents)
    decisions = [0] * k
    think = [0.0] * k
    deaths: dict[int, list[int]] = {}
    burned_by: dict[int, list[int]] = {}
    history: list[tuple[int, ...]] = []
    while True:
        for slot, a in enumerate(state.agents):
            decisions[slot] += a.alive
        actions = joint_action(state, agents, think=think)
        history.append(tuple(actions))
        result = step(state, actions)
        state = result.state
        deaths.update(result.info.get("deaths", {}))
        burned_by.update(result.info.get("burned_by", {}))
        if render is not None:
            render(state, result)
        if result.done:
            break
    for slot, agent in enumerate(agents):
        agent.episode_end(int(result.rewards[slot]))
    info = result.info
    return GameRecord(cfg.name, seed, state.step_count, info["result"],
                      list(info.get("winners", [])), list(result.rewards), deaths, decisions,
                      think, history, burned_by)


@dataclass
class SlotStats:
    """Totals for the agent in one slot over a match."""

    spec: str
    wins: int = 0
    ties: int = 0
    losses: int = 0
    deaths: int = 0
    suicides: int = 0
    """Deaths caused by the agent's own bomb, blast or flames (the paper's definition)."""
    suicides_blast: int = 0
    """Deaths by the agent's own blast on the explosion step only (the older count)."""
    decisions: int = 0
    think_s: float = 0.0

    @property
    def decisions_per_s(self) -> float:
        return self.decisions / self.think_s if self.think_s > 0 else float("inf")

    def add(self, record: GameRecord, slot: int) -> None:
        outcome = record.outcome_of(slot)
        self.wins += outcome == "win"
        self.ties += outcome == "tie"
        self.losses += outcome == "loss"
        self.deaths += slot in record.deaths
        self.suicides += slot in record.suicides
        self.suicides_blast += slot in record.suicides_blast
        self.decisions += record.decisions[slot]
        self.think_s += record.think_s[slot]


@dataclass
class MatchStats:
    """A match: per-slot totals (slot 0 is the agent the match is reported for)."""

    config: str
    agent_specs: list[str]
    games: int
    seed: int
    slots: list[SlotStats]
    lengths: list[int]
    wall_s: float = 0.0

    @property
    def mean_length(self) -> float:
        return sum(self.lengths) / len(self.lengths) if self.lengths else 0.0

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary."""
        return {
            "config": self.config, "agents": self.agent_specs, "games": self.games,
            "seed": self.seed, "mean_episode_length": self.mean_length,
            "wall_s": self.wall_s,
            "slots": [{"slot": i, "agent": s.spec, "wins": s.wins, "ties": s.ties,
                       "losses": s.losses, "deaths": s.deaths, "suicides": s.suicides,
                       "suicides_blast": s.suicides_blast,
                       "decisions": s.decisions,
                       "decisions_per_s": s.decisions_per_s if s.think_s > 0 else None}
                      for i, s in enumerate(self.slots)],
        }

    def summary(self) -> str:
        """Human-readable lines: slot 0's win/tie/loss first, then every slot."""
        s0 = self.slots[0]
        lines = [f"{self.config}: {' vs '.join(self.agent_specs)}, {self.games} games, "
                 f"seed {self.seed}, mean length {self.mean_length:.1f} steps, "
                 f"{self.wall_s:.1f} s",
                 f"slot 0 ({s0.spec}): win {s0.wins} / tie {s0.ties} / loss {s0.losses}, "
                 f"suicides {s0.suicides}"]
        for i, s in enumerate(self.slots):
            lines.append(f"  slot {i} {s.spec:>12}: wins {s.wins:4d} ties {s.ties:4d} "
                         f"losses {s.losses:4d} deaths {s.deaths:4d} suicides {s.suicides:4d} "
                         f"(by blast {s.suicides_blast:4d}) "
                         f"decisions/s {s.decisions_per_s:,.0f}")
        return "\n".join(lines)


def _play_indexed(config: GameConfig, agent_specs: Sequence[str], seed: int, index: int,
                  render: Renderer | None = None) -> GameRecord:
    agents = [make_agent(spec, seed=game_seed(seed, index, slot))
              for slot, spec in enumerate(agent_specs)]
    try:
        record = play_game(config, agents, game_seed(seed, index), render)
    finally:
        for agent in agents:
            agent.shutdown()
    record.actions = []  # matches keep only the outcome; replays use play_game directly
    return record


def _preload(modules: Sequence[str]) -> None:
    # Packages above the game (the planner) register their agents when imported; a worker
    # process started by "spawn" has to import them itself.
    for name in modules:
        importlib.import_module(name)


def _play_star(args: tuple[GameConfig, tuple[str, ...], int, int]) -> GameRecord:
    return _play_indexed(*args)


def in_order_bounded(pool: Any, fn: Callable[[Any], Any], jobs: Iterable[Any],
                     ahead: int) -> Iterator[Any]:
    """``fn(job)`` for every job, run in ``pool``, yielded in job order, with at most
    ``ahead`` jobs handed out and not yet yielded. (``Pool.imap`` would do the same but
    its feeder thread reads the whole job iterator into the task queue at once.)"""
    pending: collections.deque = collections.deque()
    it = iter(jobs)
    for job in itertools.islice(it, ahead):
        pending.append(pool.apply_async(fn, (job,)))
    while pending:
        result = pending.popleft().get()
        for job in itertools.islice(it, 1):
            pending.append(pool.apply_async(fn, (job,)))
        yield result


def run_games(config: str | GameConfig, agent_specs: Sequence[str], games: int, seed: int,
              procs: int = 1, preload: Sequence[str] = (),
              on_game: Callable[[int, GameRecord], None] | None = None,
              render: Renderer | None = None) -> MatchStats:
    """Play ``games`` games of ``config`` between agents built from ``agent_specs``
    (``make_agent`` names, one per slot), in ``procs`` processes. ``preload``: modules each
    worker process imports first (to register agents). ``on_game(index, record)`` is called
    in game order as results come in. ``render`` shows every game (one process only)."""
    cfg = get_config(config)
    specs = list(agent_specs)
    if len(specs) != cfg.num_agents:
        raise ValueError(f"{cfg.name} needs {cfg.num_agents} agents, got {len(specs)}: {specs}")
    if games < 0 or procs < 1:
        raise ValueError(f"need games >= 0 and procs >= 1 (got {games}, {procs})")
    if render is not None and procs > 1:
        raise ValueError("rendering needs procs=1: frames from several processes would mix")
    for spec in specs:
        make_agent(spec, seed=0).shutdown()  # fail early, in this process, on a bad spec
    t0 = time.perf_counter()
    # The config itself travels (not its name): a modified config keeps its changes. Jobs
    # are made as they are handed out, never listed: a match's size costs no memory.
    jobs = ((cfg, tuple(specs), seed, i) for i in range(games))
    if procs == 1 or games <= 1:
        records = (_play_indexed(*job, render=render) for job in jobs)
        pool = None
    else:
        method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
        pool = multiprocessing.get_context(method).Pool(
            min(procs, games), initializer=_preload, initargs=(tuple(preload),))
        records = in_order_bounded(pool, _play_star, jobs, ahead=4 * min(procs, games))
    stats = MatchStats(cfg.name, specs, games, seed, [SlotStats(s) for s in specs], [])
    try:
        for i, record in enumerate(records):
            for slot in range(len(specs)):
                stats.slots[slot].add(record, slot)
            stats.lengths.append(record.steps)
            if on_game is not None:
                on_game(i, record)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
    stats.wall_s = time.perf_counter() - t0
    return stats


def text_renderer(out: TextIO | None = None, delay: float = 0.0, clear: bool = True,
                  color: bool = False) -> Renderer:
    """A renderer that prints each frame as text (``env.replays.render.render_text`` where that module
    is present, else the bare ASCII board), then the result when the game ends, to ``out``
    (the current ``sys.stdout`` when None). ``clear`` redraws in place on a terminal;
    ``delay`` seconds of pause after each frame."""
    try:
        from .replays.render import render_text
    except ImportError:  # the renderer is a separate module; the bare board still works
        render_text = None

    def render(state: State, result: StepResult | None) -> None:
        if render_text is not None:
            frame = render_text(state, color=color)
        else:
            frame = f"step {state.step_count}\n" + board_to_text(state.board,
                                                                 state.config.board_size)
        if result is not None and result.done:
            frame += (f"\nresult: {Result(result.info['result']).name}, "
                      f"winners {result.info.get('winners', [])}")
        stream = out if out is not None else sys.stdout
        stream.write(("\x1b[H\x1b[2J" if clear else "") + frame + "\n")
        stream.flush()
        if delay > 0:
            time.sleep(delay)

    return render


__all__ = ["GameRecord", "MatchStats", "SlotStats", "game_seed", "play_game",
           "run_games", "text_renderer"]
