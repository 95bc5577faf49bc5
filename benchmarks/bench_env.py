"""Simulator speed against the reference's figures (issue 2).

Run:  .venv/bin/python benchmarks/bench_env.py [--quick]

Prints, each next to the reference's figure and the 5x target:
  (a) env steps/s under uniform random actions, resets included (OneVsOne-v0, ffa, mini);
  (b) bare ``env.step`` microseconds on mid-game states from real random games;
  (c) ``State.clone()`` microseconds;
  (d) rule-based agent decisions/s on observations from real games.
Every figure is the best of several repetitions, pinned to one core where possible.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

import env  # noqa: E402
from common import best_of, machine_description, per_call_us, pin_to_one_core  # noqa: E402

# The reference's figures on this kind of machine, one core (from the issue).
REF_STEPS_PER_S = {"OneVsOne-v0": 10_800, "ffa": 6_900}
REF_STEP_US = {"OneVsOne-v0": 23.0, "ffa": 32.0}
REF_CLONE_US = 2.2
REF_DECISIONS_PER_S = 2_500
TARGET = 5.0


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


def steps_per_second(config: str, steps: int, repeat: int, seed: int = 0) -> tuple[float, float]:
    """(env steps/s with resets included, mean episode length) under uniform random actions.

    Actions are drawn beforehand so the figure is the simulator's, not numpy's sampling."""
    cfg = env.get_config(config)
    actions = np.random.default_rng(seed).integers(6, size=(steps, cfg.num_agents)).tolist()
    episodes = [0]

    def run() -> None:
        rng = np.random.default_rng(seed)
        new_game, step = env.new_game, env.step
        s = new_game(cfg, rng)
        count = 1
        for acts in actions:
            s, _, done, _ = step(s, acts)
            if done:
                s = new_game(cfg, rng)
                count += 1
        episodes[0] = count

    seconds = best_of(run, repeat)
    return steps / seconds, steps / episodes[0]


def reset_us(config: str, calls: int, repeat: int) -> float:
    cfg = env.get_config(config)
    rng = np.random.default_rng(1)
    return per_call_us(lambda: env.new_game(cfg, rng), calls, repeat)


def bare_step_us(pool: list[tuple[env.State, list[int]]], repeat: int) -> float:
    step = env.step

    def run() -> None:
        for s, a in pool:
            step(s, a)

    return best_of(run, repeat) / len(pool) * 1e6


def clone_us(pool: list[tuple[env.State, list[int]]], repeat: int) -> float:
    states = [s for s, _ in pool]

    def run() -> None:
        for s in states:
            s.clone()

    def empty() -> None:
        for s in states:
            pass

    return max(best_of(run, repeat) - best_of(empty, repeat), 0.0) / len(states) * 1e6


def rule_based_decisions(config: str, count: int, repeat: int) -> dict[str, Any] | None:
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
    work = [(agents[a.id], observe(s, a.id), s) for s in states for a in s.agents if a.alive]

    def decide() -> None:
        for agent, obs, s in work:
            agent.act(obs, state=s if agent.wants_state else None)

    def observe_and_decide() -> None:
        for agent, _, s in work:
            for a in s.agents:
                if a.alive and agents[a.id] is agent:
                    agent.act(observe(s, a.id), state=s if agent.wants_state else None)

    for agent in agents:
        agent.reset()
    act_s = best_of(decide, repeat)
    with_obs_s = best_of(observe_and_decide, repeat)
    return {"decisions": len(work), "per_s": len(work) / act_s,
            "per_s_with_observe": len(work) / with_obs_s}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps and repetitions")
    args = parser.parse_args(argv)
    steps, repeat, pool_size = (20_000, 3, 300) if args.quick else (100_000, 5, 1_000)

    pinned = pin_to_one_core()
    print(f"machine: {machine_description()}")
    print(f"pinned to one core: {pinned}; best of {repeat} repetitions"
          f"{' (--quick)' if args.quick else ''}")
    t_start = time.perf_counter()

    print("(a) env steps/s, uniform random actions, resets included")
    for config in ("OneVsOne-v0", "ffa", "mini"):
        per_s, length = steps_per_second(config, steps, repeat)
        print(_line(config, per_s, "steps/s", REF_STEPS_PER_S.get(config), True)
              + f"  [mean episode {length:.0f} steps]")
    for config in ("OneVsOne-v0", "ffa", "mini"):
        print(_line(f"new_game {config}", reset_us(config, 500 if args.quick else 2000, repeat),
                    "us", None, False))

    print("(b) bare env.step on mid-game states (bombs or flames present)")
    pools = {}
    for config in ("OneVsOne-v0", "ffa"):
        pools[config] = mid_game_pool(config, pool_size, seed=3)
        print(_line(config, bare_step_us(pools[config], repeat), "us", REF_STEP_US[config],
                    False))

    print("(c) State.clone()")
    for config, pool in pools.items():
        print(_line(f"clone {config}", clone_us(pool, repeat), "us", REF_CLONE_US, False,
                    target=1.0))

    print("(d) rule-based agent decisions/s (observations of real games)")
    for config in ("OneVsOne-v0", "ffa"):
        result = rule_based_decisions(config, 100 if args.quick else 300, repeat)
        if result is None:
            print("  rule-based agent is not registered (env.agents.make_agent('rule-based'))"
                  " - figure missing")
            break
        print(_line(f"rule-based {config}", result["per_s"], "dec/s", REF_DECISIONS_PER_S, True)
              + f"  [{result['decisions']} decisions; with observe(): "
                f"{result['per_s_with_observe']:.0f}/s]")
    print(f"total benchmark time {time.perf_counter() - t_start:.1f} s")


if __name__ == "__main__":
    main()
