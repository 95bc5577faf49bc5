"""The compiled rule-based agent's decisions/s against the readable one's (issue 19).

Run:  .venv/bin/python benchmarks/bench_rule_based.py [--quick] [--wall]

On the positions of real games between rule-based agents (every living agent's view of every
state of ``--games`` games per config, step limit ``--steps``), in one run:
  * ``rule-based-py`` (`env.agents.rule_based.RuleBasedAgent`) on the observation dicts;
  * ``rule-based`` (`env.agents.compiled_rule_based.CompiledRuleBasedAgent`) on the same dicts
    (``act``: what play, record, the Gymnasium and PettingZoo envs and the demonstrators do);
  * the same agent on the packed states, one call per decision (``act_packed``);
  * the packed states in one compiled loop (``decide_packed`` per decision, no Python in
    between: the cost inside the planner's rollouts).
Each figure is decisions per CPU second (``--wall``: wall clock), the work timed in chunks
counted at their fastest of ``--repeat`` (`common.chunked_best`), pinned to one core; the
ratio to the readable agent is printed next to it. The issue's goal: >= 20x.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from common import CPU_CLOCK, WALL_CLOCK, chunked_best, machine_description, \
    pin_to_one_core  # noqa: E402
from env.agents.rule_based import RuleBasedAgent  # noqa: E402
from env.board import new_game  # noqa: E402
from env.config import get_config  # noqa: E402
from env.compiled.kernel import pack  # noqa: E402
from env.agents.compiled_rule_based import CompiledRuleBasedAgent  # noqa: E402
from env.compiled.rule_based import MEM_LEN, decide_packed, new_memory  # noqa: E402
from env.compiled.kernel import njit  # noqa: E402
from env.observe import observe  # noqa: E402
from env.rules import step  # noqa: E402

CHUNK = 200
GOAL = 20.0


def positions(config: str, games: int, steps: int):
    """``(agent id, observation, packed state)`` of every living agent on every state of
    ``games`` games of rule-based agents (wariness 2) capped at ``steps`` steps."""
    cfg = dataclasses.replace(get_config(config), max_steps=steps)
    out = []
    for g in range(games):
        state = new_game(cfg, 500 + g)
        agents = [CompiledRuleBasedAgent(g * 10 + i) for i in range(cfg.num_agents)]
        for i, a in enumerate(agents):
            a.init_agent(i, cfg)
        while True:
            packed = pack(state)
            actions = [0] * cfg.num_agents
            for ag in state.agents:
                if ag.alive:
                    obs = observe(state, ag.id)
                    out.append((ag.id, obs, packed))
                    actions[ag.id] = agents[ag.id].act(obs)
            result = step(state, actions)
            state = result.state
            if result.done:
                break
    return cfg, out


@njit(cache=True, nogil=True)
def _decide_all(cfg, nb, masks, states, memories, ints, bits):
    total = 0
    for k in range(states.shape[0]):
        total += decide_packed(cfg, nb, masks, states[k], memories[k], ints, bits)
    return total


def measure(config: str, games: int, steps: int, repeat: int, clock) -> dict[str, float]:
    cfg, work = positions(config, games, steps)
    readable = [RuleBasedAgent(i) for i in range(cfg.num_agents)]
    compiled = [CompiledRuleBasedAgent(i) for i in range(cfg.num_agents)]
    for i in range(cfg.num_agents):
        readable[i].init_agent(i, cfg)
        compiled[i].init_agent(i, cfg)
    chunks = [work[k:k + CHUNK] for k in range(0, len(work), CHUNK)]

    def py(c: int) -> None:
        for i, obs, _ in chunks[c]:
            readable[i].act(obs)

    def on_dict(c: int) -> None:
        for i, obs, _ in chunks[c]:
            compiled[i].act(obs)

    def on_packed(c: int) -> None:
        for i, _, s in chunks[c]:
            compiled[i].act_packed(s)

    lay_cfg, nb, masks, ints, bits = compiled[0].packed_args
    states = np.stack([s for _, _, s in work])
    memories = np.zeros((len(work), MEM_LEN), dtype=np.int64)
    for k, (i, _, _) in enumerate(work):
        new_memory(i, cfg, 2, k, memories[k])
    bounds = [(k, min(k + CHUNK, len(work))) for k in range(0, len(work), CHUNK)]
    _decide_all(lay_cfg, nb, masks, states[:1], memories[:1].copy(), ints, bits)  # compile

    def in_loop(c: int) -> None:
        a, b = bounds[c]
        _decide_all(lay_cfg, nb, masks, states[a:b], memories[a:b], ints, bits)

    on_dict(0)
    on_packed(0)
    n = len(work)
    out = {"decisions": n}
    for name, fn in (("rule-based-py", py), ("rule-based act(obs)", on_dict),
                     ("rule-based act_packed(s)", on_packed),
                     ("rule-based compiled loop", in_loop)):
        out[name] = n / chunked_best(fn, len(chunks), repeat, clock)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer games")
    ap.add_argument("--wall", action="store_true", help="wall clock instead of CPU time")
    ap.add_argument("--games", type=int, default=None)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    games = args.games or (4 if args.quick else 12)
    clock = WALL_CLOCK if args.wall else CPU_CLOCK
    pinned = pin_to_one_core()
    print(machine_description() + ("; pinned to one core" if pinned else ""))
    print(f"{'wall' if args.wall else 'CPU'} time; {games} rule-based games per config, "
          f"up to {args.steps} steps; best of {args.repeat} per chunk of {CHUNK}")
    for config in ("OneVsOne-v0", "ffa", "team"):
        r = measure(config, games, args.steps, args.repeat, clock)
        base = r["rule-based-py"]
        print(f"{config}: {r['decisions']} decisions")
        for name in ("rule-based-py", "rule-based act(obs)", "rule-based act_packed(s)",
                     "rule-based compiled loop"):
            ratio = r[name] / base
            mark = "" if name == "rule-based-py" else (
                f"  x{ratio:5.1f} vs rule-based-py (goal x{GOAL:.0f}: "
                f"{'met' if ratio >= GOAL else 'missed'})")
            print(f"  {name:<26} {r[name]:>12,.0f} dec/s{mark}")


if __name__ == "__main__":
    main()
