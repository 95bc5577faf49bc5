"""Simulator speed against the reference's figures (issue 2).

Run:  .venv/bin/python benchmarks/bench_env.py [--quick]

Prints, each next to the reference's figure and the 5x target:
  (a) env steps/s under uniform random actions, resets included (OneVsOne-v0, ffa, mini);
  (b) bare ``env.step`` microseconds on mid-game states from real random games, and the
      compiled in-place kernel (`env.compiled.kernel.step_inplace`) on the same states;
  (c) ``State.clone()`` microseconds;
  (d) rule-based agent decisions/s on observations from real games;
  (e) ``PommermanEnv.step`` steps/s with the work of the reference's ``env.step``: uniform
      random actions, every agent's observation dict, rewards, done, info, and ``reset``
      (which observes too) at every episode end, for the kernel engine (the default) and,
      in the same run, the reference engine (`env.rules.step` + `env.observe`).
  (f) the Gymnasium env's ``step`` (`env.adapters.gym`, needs the ``gym`` extra) per second:
      the learner's 28 planes, its opponent's choice, ``reset`` at every episode end, on mini
      against Static and against Rule-based; and the PettingZoo env's (``pettingzoo``
      extra: every agent's planes) on mini and ffa; for the kernel engine (the default) and
      the reference engine in the same run.
  (a) is a bare ``env.step`` (the pure function, no observations) while the reference's
  figure is its whole ``env.step``; (e) and (f) do the same work on both sides.
Each figure's work is timed in short chunks, each chunk counted at its fastest of several
repetitions (`common.chunked_best`), pinned to one core where possible, in this process's
CPU time (``--wall`` for wall time: on a shared machine wall time mostly measures the other
processes). ``--phases`` adds where a step's time goes, phase by phase,
and the floor of this design: the cost of a step whose rule phases took no time at all.
"""
from __future__ import annotations

import argparse
import importlib
import io
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from types import ModuleType
from typing import Any, Callable

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

import env  # noqa: E402
from common import CPU_CLOCK, WALL_CLOCK, best_of, chunked_best, machine_description, \
    per_call_us, pin_to_one_core  # noqa: E402
from env import rules  # noqa: E402
from env.state import AgentState, Bomb, State  # noqa: E402

# The reference's figures on this kind of machine, one core (from the issue).
REF_STEPS_PER_S = {"OneVsOne-v0": 10_800, "ffa": 6_900}
REF_STEP_US = {"OneVsOne-v0": 23.0, "ffa": 32.0}
REF_CLONE_US = 2.2
REF_DECISIONS_PER_S = 2_500
TARGET = 5.0
STEP_CHUNK = 2_000


def _line(label: str, value: float, unit: str, ref: float | None, higher_is_better: bool,
          target: float | None = None) -> str:
    """One result row: figure, reference, speed-up over it, and the share of the target."""
    text = f"  {label:<34} {value:>10.2f} {unit:<10}"
    if ref is None:
        return text + "  (no reference figure)"
    speedup = value / ref if higher_is_better else ref / value if value else float("inf")
    goal = target if target is not None else (ref * TARGET if higher_is_better else ref / TARGET)
    if higher_is_better:
        of_target = value / goal
    else:
        of_target = goal / value if value else float("inf")
    return (text + f"  ref {ref:>9.2f}  x{speedup:5.2f} vs ref  target {goal:>9.2f}"
            f"  ({of_target:4.2f} of target{' MET' if of_target >= 1 else ''})")


def random_game_states(config: str, games: int, seed: int) -> list[tuple[env.State, list[int]]]:
    """Every (state, next joint action) along ``games`` uniform-random games of ``config``."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(games):
        s = env.new_game(config, rng)
        done = False
        while not done:
            acts = rng.integers(6, size=len(s.agents)).tolist()
            out.append((s, acts))
            s, _, done, _ = env.step(s, acts)
    return out


def mid_game_pool(config: str, size: int, seed: int) -> list[tuple[env.State, list[int]]]:
    """``size`` states past step 20 with bombs or flames on the board, from random games,
    each with the action actually played from it (so steps see real explosions/kicks)."""
    pool: list[tuple[env.State, list[int]]] = []
    game_seed = seed
    while len(pool) < size:
        pool.extend((s, a) for s, a in random_game_states(config, 20, game_seed)
                    if s.step_count >= 20 and (s.bombs or s.flames))
        game_seed += 1
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(pool), size=size, replace=False)
    return [pool[int(k)] for k in picks]


def load_baseline(rev: str) -> ModuleType:
    """The ``env`` package as it was at git revision ``rev``, imported as ``env_baseline``
    (from a temporary folder), so one run can time it beside the working tree's."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        archive = subprocess.run(["git", "-C", root, "archive", rev, "env"], check=True,
                                 capture_output=True, timeout=60).stdout
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"--baseline {rev}: git archive failed: {e.stderr.decode().strip()}")
    folder = tempfile.mkdtemp(prefix="bench_env_baseline_")
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(folder, filter="data")
    os.rename(os.path.join(folder, "env"), os.path.join(folder, "env_baseline"))
    sys.path.insert(0, folder)
    return importlib.import_module("env_baseline")


def as_baseline(sim: ModuleType, pool: list[tuple[env.State, list[int]]]
                ) -> list[tuple[Any, list[int]]]:
    """The pool's states rebuilt as ``sim``'s own State objects (through the state JSON)."""
    return [(sim.state_from_dict(env.state_to_dict(s)), a) for s, a in pool]


def steps_per_second(config: str, steps: int, repeat: int, clock, seed: int = 0,
                     sim: ModuleType = env) -> tuple[float, float]:
    """(env steps/s with resets included, mean episode length) under uniform random actions
    in simulator ``sim`` (this tree's ``env`` or a baseline).

    Actions are drawn beforehand so the figure is the simulator's, not numpy's sampling.
    The steps run as chunks of ``STEP_CHUNK``, each from its own seeded first game (so its
    work is the same every repetition) and each counted at its fastest (`chunked_best`)."""
    cfg = sim.get_config(config)
    chunks = max(1, steps // STEP_CHUNK)
    actions = np.random.default_rng(seed).integers(
        6, size=(chunks, STEP_CHUNK, cfg.num_agents)).tolist()
    episodes = [0] * chunks

    def run(i: int) -> None:
        rng = np.random.default_rng([seed, i])
        new_game, step = sim.new_game, sim.step
        s = new_game(cfg, rng)
        count = 1
        for acts in actions[i]:
            s, _, done, _ = step(s, acts)
            if done:
                s = new_game(cfg, rng)
                count += 1
        episodes[i] = count

    seconds = chunked_best(run, chunks, repeat, clock)
    return chunks * STEP_CHUNK / seconds, chunks * STEP_CHUNK / sum(episodes)


def env_steps_per_second(config: str, steps: int, repeat: int, clock, engine: str,
                         seed: int = 0) -> float:
    """``PommermanEnv(config, engine=engine).step`` per second with the reference's work per
    step (observations for every agent, rewards, done, info), ``reset`` (with its
    observations) whenever an episode ends; uniform random actions drawn beforehand; chunks
    of ``STEP_CHUNK`` steps, each from its own seeded first board, each at its fastest."""
    from env.adapters.pomme_env import PommermanEnv

    cfg = env.get_config(config)
    chunks = max(1, steps // STEP_CHUNK)
    actions = np.random.default_rng(seed).integers(
        6, size=(chunks, STEP_CHUNK, cfg.num_agents)).tolist()
    e = PommermanEnv(config, engine=engine)

    def run(i: int) -> None:
        e.reset(seed * 1_000 + i)
        reset, step = e.reset, e.step
        for acts in actions[i]:
            _, _, done, _ = step(acts)
            if done:
                reset()

    return chunks * STEP_CHUNK / chunked_best(run, chunks, repeat, clock)


def gym_steps_per_second(opponent: str, steps: int, repeat: int, clock, engine: str,
                         seed: int = 0) -> float:
    """``PommermanGymEnv("mini", opponent, engine=engine).step`` per second, planes
    observations, ``reset`` whenever an episode ends; the learner's uniform random actions
    drawn beforehand; chunks of ``STEP_CHUNK`` steps, each from its own seeded reset."""
    from env.adapters.gym import PommermanGymEnv

    chunks = max(1, steps // STEP_CHUNK)
    actions = np.random.default_rng(seed).integers(6, size=(chunks, STEP_CHUNK)).tolist()
    e = PommermanGymEnv("mini", opponent=opponent, engine=engine)

    def run(i: int) -> None:
        e.reset(seed=seed * 1_000 + i)
        reset, step = e.reset, e.step
        for a in actions[i]:
            _, _, terminated, truncated, _ = step(a)
            if terminated or truncated:
                reset()

    return chunks * STEP_CHUNK / chunked_best(run, chunks, repeat, clock)


def parallel_steps_per_second(config: str, steps: int, repeat: int, clock, engine: str,
                              seed: int = 0) -> float:
    """``PommermanParallelEnv(config, engine=engine).step`` per second, every agent's planes,
    ``reset`` whenever the game ends; every agent's uniform random actions drawn beforehand
    (an agent gone takes none); chunks of ``STEP_CHUNK`` steps, each from its own seeded
    reset."""
    from env.adapters.pettingzoo import PommermanParallelEnv

    chunks = max(1, steps // STEP_CHUNK)
    e = PommermanParallelEnv(config, engine=engine)
    k = e.config.num_agents
    draws = np.random.default_rng(seed).integers(6, size=(chunks, STEP_CHUNK, k)).tolist()
    names = list(e.possible_agents)

    def run(i: int) -> None:
        e.reset(seed=seed * 1_000 + i)
        step = e.step
        for acts in draws[i]:
            step({a: acts[j] for j, a in enumerate(names) if a in e.agents})
            if not e.agents:
                e.reset()

    return chunks * STEP_CHUNK / chunked_best(run, chunks, repeat, clock)


def reset_us(config: str, calls: int, repeat: int, clock, sim: ModuleType = env) -> float:
    """Microseconds per ``new_game`` with a shared Generator (chunks of 100 calls)."""
    cfg = sim.get_config(config)
    new_game = sim.new_game
    chunks = max(1, calls // 100)

    def run(i: int) -> None:
        rng = np.random.default_rng([1, i])
        for _ in range(100):
            new_game(cfg, rng)

    return chunked_best(run, chunks, repeat, clock) / (chunks * 100) * 1e6


def bare_step_us(pool: list[tuple[env.State, list[int]]], repeat: int, clock,
                 sim: ModuleType = env) -> float:
    """Microseconds per ``sim.step`` over ``pool`` (chunks of 50 states)."""
    step = sim.step
    pieces = [pool[k:k + 50] for k in range(0, len(pool), 50)]

    def run(i: int) -> None:
        for s, a in pieces[i]:
            step(s, a)

    return chunked_best(run, len(pieces), repeat, clock) / len(pool) * 1e6


def kernel_step_us(pool: list[tuple[env.State, list[int]]], repeat: int, clock) -> float:
    """Microseconds per step of the compiled in-place kernel (`env.compiled.kernel`) over ``pool``,
    called from Python one step at a time, the copy of the packed state into the work
    vector included (what a caller pays to step a state it keeps)."""
    import numpy as np

    from env.compiled.kernel import Workspace, layout, pack, step_inplace

    config = pool[0][0].config
    lay, ws = layout(config), Workspace(config)
    packed = [(pack(s), np.asarray(a, dtype=np.int64)) for s, a in pool]
    work = packed[0][0].copy()
    cfg, nb, ints, cells, rewards, deaths = (lay.cfg, lay.neighbors, ws.ints, ws.cells,
                                             ws.rewards, ws.deaths)
    pieces = [packed[k:k + 50] for k in range(0, len(packed), 50)]

    def run(i: int) -> None:
        for s, a in pieces[i]:
            work[:] = s
            step_inplace(cfg, nb, work, a, ints, cells, rewards, deaths)

    run(0)  # compile, or load from numba's cache, outside the timing
    return chunked_best(run, len(pieces), repeat, clock) / len(pool) * 1e6


# The phase functions of `env.rules.step`, in the order it calls them; anything else step()
# does (per-agent lists, applying moves and pick-ups, painting, deaths, building the new
# State) is reported as its glue.
PHASES = ("_age_flames", "_agent_intents", "_bomb_intents", "_may_conflict", "_resolve_moves",
          "_tick_and_explode", "outcome")


def phase_breakdown(pool: list[tuple[env.State, list[int]]], repeat: int
                    ) -> tuple[float, float, dict[str, tuple[float, float]]]:
    """(step us, floor us, {phase: (us per step, calls per step)}) on ``pool``.

    For every state, in turn: the plain step, the floor (`floor_step`) and the step with a
    timer around each phase function of `env.rules`. Each figure is the per-state minimum
    over ``repeat`` rounds (a step is ~20 us, so most single steps run undisturbed even on
    a loaded machine), averaged over the pool; a phase timer's own cost, calibrated on an
    empty call, is subtracted. The glue is the plain step less the phases."""
    clock = time.perf_counter_ns  # vDSO: far cheaper per call than a CPU-time clock
    originals = {name: getattr(rules, name) for name in PHASES if hasattr(rules, name)}
    spent = dict.fromkeys(originals, 0)
    calls = dict.fromkeys(originals, 0)
    timed = _timer(clock, spent, calls)
    wrapped = {name: timed(name, fn) for name, fn in originals.items()}
    n = len(pool)
    total = [float("inf")] * n
    floor = [float("inf")] * n
    best = {name: [float("inf")] * n for name in originals}
    count = dict.fromkeys(originals, 0)
    step = rules.step
    try:
        for _ in range(repeat):
            for k, (s, a) in enumerate(pool):
                t0 = clock()
                step(s, a)
                t1 = clock()
                floor_step(s)
                t2 = clock()
                total[k] = min(total[k], t1 - t0)
                floor[k] = min(floor[k], t2 - t1)
                for name in originals:
                    spent[name] = calls[name] = 0
                vars(rules).update(wrapped)
                step(s, a)
                vars(rules).update(originals)
                for name in originals:
                    best[name][k] = min(best[name][k], spent[name])
                    count[name] += calls[name]
    finally:
        vars(rules).update(originals)
    inner = _timer_cost(clock)
    calls_per_step = {name: count[name] / (n * repeat) for name in originals}
    phases = {name: (max(sum(best[name]) / n - calls_per_step[name] * inner, 0.0) / 1e3,
                     calls_per_step[name]) for name in originals}
    return sum(total) / n / 1e3, sum(floor) / n / 1e3, phases


def _timer(clock, spent: dict[str, int], calls: dict[str, int]):
    """``timed(name, fn)``: ``fn`` wrapped to add its time to ``spent[name]`` and count
    ``calls[name]``."""
    def timed(name, fn):
        def wrapper(*args):
            t0 = clock()
            result = fn(*args)
            spent[name] += clock() - t0
            calls[name] += 1
            return result
        return wrapper
    return timed


def _timer_cost(clock) -> float:
    """Nanoseconds a phase timer adds to the phase it reads: the minimum over many calls of
    an empty function taking seven arguments, as the phases do."""
    def empty(*args):
        return None

    args = tuple(range(7))
    best = float("inf")
    for _ in range(2_000):
        t0 = clock()
        empty(*args)
        best = min(best, clock() - t0)
    return best


def floor_step(s: env.State) -> None:
    """The part of a step that no rule phase can avoid in this design: copy the board,
    read the agents, build the new State with its agent, bomb and flame tuples, and
    compute done/rewards/info."""
    new = tuple.__new__
    board = bytearray(s.board)
    ids, positions, alive, ammo, blast, kick = map(list, zip(*s.agents))
    agents = tuple(new(AgentState, f) for f in zip(ids, positions, alive, ammo, blast, kick))
    bombs = tuple(new(Bomb, list(b)) for b in s.bombs)
    state = State(s.config, s.step_count + 1, bytes(board), agents, bombs, tuple(s.flames),
                  s.items)
    rules.outcome(state)


def compiled_floor_us(pool: list[tuple[env.State, list[int]]], repeat: int, clock
                      ) -> tuple[int, float, float | None]:
    """What a compiled step would pay at least, measured from Python: (bytes of a packed
    state, us of one C call that reads such a state and returns a fresh one of the same
    size (``bytes.translate``), us of calling a C function through ctypes (None where libc
    cannot be loaded)). A packed state holds the board plus 6 bytes per agent, 5 per bomb,
    2 per flame and 2 per hidden item."""
    import ctypes
    import ctypes.util

    size = max(len(s.board) + 6 * len(s.agents) + 5 * len(s.bombs) + 2 * len(s.flames)
               + 2 * len(s.items) for s, _ in pool)
    packed, table = bytes(size), bytes(range(256))
    c_call = per_call_us(lambda: packed.translate(table), 20_000, repeat, clock)
    try:
        c_abs = ctypes.CDLL(ctypes.util.find_library("c")).abs
    except OSError:
        return size, c_call, None
    c_abs.argtypes, c_abs.restype = [ctypes.c_int], ctypes.c_int
    return size, c_call, per_call_us(lambda: c_abs(-3), 20_000, repeat, clock)


def clone_us(pool: list[tuple[env.State, list[int]]], repeat: int, clock) -> float:
    states = [s for s, _ in pool]

    def run() -> None:
        for s in states:
            s.clone()

    def empty() -> None:
        for s in states:
            pass

    return max(best_of(run, repeat, clock) - best_of(empty, repeat, clock), 0.0) \
        / len(states) * 1e6


def rule_based_decisions(config: str, count: int, repeat: int, clock
                         ) -> dict[str, Any] | None:
    """Decisions/s of ``make_agent("rule-based")`` on observations of real random games, or
    None when that agent is not registered (yet)."""
    from env.agents import agent_names, make_agent
    from env.observe import observe

    if "rule-based" not in agent_names():
        return None
    cfg = env.get_config(config)
    states = [s for s, _ in mid_game_pool(config, count, seed=7)]
    agents = []
    for i in range(cfg.num_agents):
        agent = make_agent("rule-based", seed=i)
        agent.init_agent(i, cfg)
        agents.append(agent)
    work = [(agents[a.id], a.id, observe(s, a.id), s)
            for s in states for a in s.agents if a.alive]
    pieces = [work[k:k + 50] for k in range(0, len(work), 50)]

    def decide(i: int) -> None:
        for agent, _, obs, s in pieces[i]:
            agent.act(obs, state=s if agent.wants_state else None)

    def observe_and_decide(i: int) -> None:
        for agent, agent_id, _, s in pieces[i]:
            agent.act(observe(s, agent_id), state=s if agent.wants_state else None)

    for agent in agents:
        agent.reset()
    act_s = chunked_best(decide, len(pieces), repeat, clock)
    with_obs_s = chunked_best(observe_and_decide, len(pieces), repeat, clock)
    return {"decisions": len(work), "per_s": len(work) / act_s,
            "per_s_with_observe": len(work) / with_obs_s}


def _engines_line(label: str, steps_per_second: Callable[[str], float]) -> str:
    """One (f) row: the kernel engine's steps/s, and the reference engine's in the same run."""
    fast, slow = steps_per_second("kernel"), steps_per_second("reference")
    return (f"  {label:<14} kernel engine {fast:>10.2f} steps/s  [reference engine in this "
            f"run: {slow:.2f} steps/s; x{fast / slow:.2f}]")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps and repetitions")
    parser.add_argument("--wall", action="store_true", help="time in wall time, not CPU time")
    parser.add_argument("--phases", action="store_true",
                        help="also print the per-phase breakdown of a step and its floor")
    parser.add_argument("--baseline", metavar="REV",
                        help="also time env/ as of git revision REV in this run (ratios)")
    parser.add_argument("--only", default="a,b,c,d,e,f",
                        help="sections to run, comma-separated (a-d run together; 'e' or "
                             "'f' alone runs only that one)")
    args = parser.parse_args(argv)
    only = set(args.only.split(","))
    base = load_baseline(args.baseline) if args.baseline else None

    def vs_base(ours: float, theirs: float, higher_is_better: bool) -> str:
        ratio = ours / theirs if higher_is_better else theirs / ours
        return f"  [baseline {args.baseline}: {theirs:.2f}; x{ratio:.2f} faster]"

    steps, repeat, pool_size = (20_000, 3, 300) if args.quick else (100_000, 5, 1_000)
    clock = WALL_CLOCK if args.wall else CPU_CLOCK

    pinned = pin_to_one_core()
    print(f"machine: {machine_description()}")
    print(f"pinned to one core: {pinned}; fastest of {repeat} repetitions per chunk; "
          f"{'wall' if args.wall else 'CPU'} time{' (--quick)' if args.quick else ''}")
    t_start = time.perf_counter()

    if "e" in only:
        print("(e) PommermanEnv.step, the reference's env.step work (observations for every "
              "agent, rewards, done, info, resets), uniform random actions")
        for config in ("OneVsOne-v0", "ffa", "mini"):
            fast = env_steps_per_second(config, steps, repeat, clock, "kernel")
            slow = env_steps_per_second(config, steps, repeat, clock, "reference")
            print(_line(f"{config} kernel engine", fast, "steps/s", REF_STEPS_PER_S.get(config),
                        True) + f"  [reference engine in this run: {slow:.2f} steps/s; "
                                f"x{fast / slow:.2f}]")
    if "f" in only:
        try:
            import env.adapters.gym  # noqa: F401
        except ImportError:
            print("(f) skipped: the Gymnasium env needs the gym extra (pip install -e '.[gym]')")
        else:
            print("(f) PommermanGymEnv.step on mini, planes, the learner's uniform random "
                  "actions, resets")
            for opponent in ("static", "rule-based"):
                print(_engines_line(f"vs {opponent}", lambda engine: gym_steps_per_second(
                    opponent, steps // 5, repeat, clock, engine)))
        try:
            import env.adapters.pettingzoo  # noqa: F401
        except ImportError:
            print("(f) PettingZoo skipped: it needs the pettingzoo extra")
        else:
            print("(f) PommermanParallelEnv.step, every agent's planes, uniform random "
                  "actions, resets")
            for config in ("mini", "ffa"):
                print(_engines_line(config, lambda engine: parallel_steps_per_second(
                    config, steps // 5, repeat, clock, engine)))
    if not only & {"a", "b", "c", "d"}:
        print(f"total benchmark time {time.perf_counter() - t_start:.1f} s")
        return

    print("(a) bare env.step (the pure function, no observations) steps/s, uniform random "
          "actions, resets included; the reference figure is its whole env.step")
    for config in ("OneVsOne-v0", "ffa", "mini"):
        per_s, length = steps_per_second(config, steps, repeat, clock)
        print(_line(config, per_s, "steps/s", REF_STEPS_PER_S.get(config), True)
              + f"  [mean episode {length:.0f} steps]"
              + (vs_base(per_s, steps_per_second(config, steps, repeat, clock, sim=base)[0],
                         True) if base else ""))
    for config in ("OneVsOne-v0", "ffa", "mini"):
        calls = 500 if args.quick else 2000
        us = reset_us(config, calls, repeat, clock)
        print(_line(f"new_game {config}", us, "us", None, False)
              + (vs_base(us, reset_us(config, calls, repeat, clock, sim=base), False)
                 if base else ""))

    print("(b) bare env.step on mid-game states (bombs or flames present)")
    pools = {}
    for config in ("OneVsOne-v0", "ffa"):
        pools[config] = mid_game_pool(config, pool_size, seed=3)
        us = bare_step_us(pools[config], repeat, clock)
        print(_line(config, us, "us", REF_STEP_US[config], False)
              + (vs_base(us, bare_step_us(as_baseline(base, pools[config]), repeat, clock,
                                          sim=base), False) if base else ""))
    for config in ("OneVsOne-v0", "ffa"):
        kus = kernel_step_us(pools[config], repeat, clock)
        print(_line(f"{config} kernel, in place", kus, "us",
                    REF_STEP_US[config], False)
              + f"  [x{bare_step_us(pools[config], repeat, clock) / kus:.1f} vs env.step "
                f"in this run]")

    print("(c) State.clone()")
    for config, pool in pools.items():
        us = clone_us(pool, repeat, clock)
        print(_line(f"clone {config}", us, "us", REF_CLONE_US, False, target=1.0)
              + (vs_base(us, clone_us(as_baseline(base, pool), repeat, clock), False)
                 if base else ""))

    print("(d) rule-based agent decisions/s (observations of real games)")
    for config in ("OneVsOne-v0", "ffa"):
        result = rule_based_decisions(config, 100 if args.quick else 300, repeat, clock)
        if result is None:
            print("  rule-based agent is not registered (env.agents.make_agent('rule-based'))"
                  " - figure missing")
            break
        print(_line(f"rule-based {config}", result["per_s"], "dec/s", REF_DECISIONS_PER_S, True)
              + f"  [{result['decisions']} decisions; with observe(): "
                f"{result['per_s_with_observe']:.0f}/s]")

    if args.phases:
        print("where a bare step's time goes (wall time, per-state minimum of timers around each"
              " phase function)")
        for config, pool in pools.items():
            total, floor, phases = phase_breakdown(pool, repeat)
            print(f"  {config}: step {total:.2f} us")
            for name, (us, per_step) in phases.items():
                print(f"    {name:<20} {us:6.2f} us  {100 * us / total:5.1f}%"
                      f"  ({per_step:.2f} calls/step)")
            glue = total - sum(us for us, _ in phases.values())
            print(f"    {'glue in step()':<20} {glue:6.2f} us  {100 * glue / total:5.1f}%")
            print(f"    floor (no rule work) {floor:6.2f} us  = {floor / total:.2f} of the step;"
                  f" the 5x target is {REF_STEP_US[config] / TARGET:.2f} us")
            size, c_call, c_types = compiled_floor_us(pool, repeat, clock)
            print(f"    compiled floor: a C call returning a fresh {size}-byte packed state "
                  f"{c_call:.2f} us (lambda included); a ctypes call "
                  + (f"{c_types:.2f} us" if c_types is not None else "n/a (no libc)"))
    print(f"total benchmark time {time.perf_counter() - t_start:.1f} s")


if __name__ == "__main__":
    main()
