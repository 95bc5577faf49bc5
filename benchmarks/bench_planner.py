"""Planner speed against the reference's figures (issue 3).

Run:  .venv/bin/python benchmarks/bench_planner.py [--quick] [--max-procs N]

Prints, on `mini` mid-game states from real games (rule-based against rule-based):
  (a) the rollouts alone of one 75-rollout, depth-20 move: 1500 bare ``env.step`` calls under
      uniform random actions (restarting from the state when a game ends), against the
      reference's 16 ms (hand-written clone, bare step) and 48 ms (JSON save/restore);
      and the same 1500 steps through the compiled in-place kernel (`env.compiled.kernel`);
  (b) milliseconds per move of the whole search at 75 and 150 rollouts, depth 20 and the
      default depth, the simulated steps per second inside it, for the compiled search
      (the default) and the Python search timed in this same run (their ratio), the Python
      search's ratio to (a) (the tree's overhead) and the compiled one's to the 3 ms target;
  (c) one 75-rollout, depth-20 move with every agent rule-based in the rollouts, against the
      reference's 0.84 s: the Python search (``rule-based-py``) and the compiled one (the
      compiled agent; `bench_rollout_policies.py` times it against random rollouts);
  (d) moves per second through the service with 1..N planner processes, against the
      in-process planner on one core timed in this run (the scaling).
(a)-(c) are pinned to one core and are the best of several repetitions.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

import env  # noqa: E402
from common import best_of, machine_description, pin_to_one_core  # noqa: E402
from planner_service.mcts import MCTSConfig, search  # noqa: E402

REF_ROLLOUTS_MS = 16.0  # reference, hand-written clone and bare step
REF_ROLLOUTS_JSON_MS = 48.0  # reference, JSON save/restore
REF_RULE_BASED_S = 0.84  # reference, every rollout agent rule-based
TARGET_MS = 3.0  # the target for a 75-rollout, depth-20 move


def mid_game_states(count: int, seed: int, config: str = "mini", last_step: int = 120,
                    seed_stride: int = 2) -> list[env.State]:
    """``count`` states of ``config`` between step 20 and ``last_step`` of rule-based games,
    every agent alive (three picked per game). Game g's agent i is seeded ``seed * 1000 +
    g * seed_stride + i``; the scripts keep the strides their recorded figures were run with."""
    from env.agents import make_agent
    from env.observe import observe

    rng = np.random.default_rng(seed)
    out: list[env.State] = []
    game = 0
    while len(out) < count:
        s = env.new_game(config, int(rng.integers(2**31)))
        agents = [make_agent("rule-based", seed=seed * 1000 + game * seed_stride + i)
                  for i in range(len(s.agents))]
        for i, a in enumerate(agents):
            a.init_agent(i, s.config)
            a.reset()
        pick = set(int(x) for x in rng.choice(np.arange(20, last_step), size=3, replace=False))
        done = False
        while not done and s.step_count < last_step:
            if s.step_count in pick and all(a.alive for a in s.agents):
                out.append(s)
            acts = [a.act(observe(s, i)) for i, a in enumerate(agents)]
            s, _, done, _ = env.step(s, acts)
        game += 1
    return out[:count]


def rollouts_alone_s(state: env.State, rollouts: int, depth: int, seed: int) -> tuple[float, int]:
    """(wall seconds, steps) of ``rollouts`` rollouts of up to ``depth`` bare random steps
    from ``state`` (a rollout ends early when the game does)."""
    rng = np.random.default_rng(seed)
    actions = rng.integers(6, size=(rollouts * depth, len(state.agents))).tolist()
    step = env.step
    steps = [0]

    def run() -> None:
        k = 0
        for _ in range(rollouts):
            s = state
            for _ in range(depth):
                r = step(s, actions[k])
                k += 1
                if r.done:
                    break
                s = r.state
        steps[0] = k

    return best_of(run, 3), steps[0]


def kernel_rollouts_alone_s(state: env.State, rollouts: int, depth: int,
                            seed: int) -> tuple[float, int]:
    """`rollouts_alone_s` through the compiled kernel: copy the packed state, step in place."""
    from env.compiled.kernel import Workspace, layout, pack, step_inplace

    lay = layout(state.config)
    ws = Workspace(state.config)
    root = pack(state)
    work = root.copy()
    rng = np.random.default_rng(seed)
    actions = rng.integers(6, size=(rollouts * depth, len(state.agents))).astype(np.int64)
    steps = [0]

    def run() -> None:
        k = 0
        for _ in range(rollouts):
            work[:] = root
            for _ in range(depth):
                done = step_inplace(lay.cfg, lay.neighbors, work, actions[k], ws.ints,
                                    ws.cells, ws.rewards, ws.deaths)
                k += 1
                if done:
                    break
        steps[0] = k

    run()  # compile or load from the cache outside the timing
    return best_of(run, 3), steps[0]


def bench_search(states, config: MCTSConfig, repeat: int,
                 policy_fn=None) -> tuple[float, float]:
    """(mean ms per move, simulated steps per second) over ``states``, best of ``repeat``
    (``policy_fn``: the network of ``rollout_policy = "policy"``)."""
    per_state = []
    steps = 0
    for i, s in enumerate(states):
        best, best_steps = float("inf"), 0
        for r in range(repeat):
            result = search(s, 0, config, i * 100 + r, policy_fn)
            if result.elapsed_s < best:
                best, best_steps = result.elapsed_s, result.simulated_steps
        per_state.append(best)
        steps += best_steps
    return 1000 * float(np.mean(per_state)), steps / sum(per_state)


def start_service(procs: int, config: MCTSConfig, prefetch: int):
    """Start ``pi-a3c planner`` as its own process, as in production (its broker does not
    share this process's GIL); returns ``(process, endpoint)`` once every planner is ready.
    The caller stops it with `stop_service`."""
    import subprocess

    import zmq

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    probe = zmq.Context.instance().socket(zmq.ROUTER)
    port = probe.bind_to_random_port("tcp://127.0.0.1")
    probe.close(linger=0)  # free again for the service (a race with other programs: rare)
    endpoint = f"tcp://127.0.0.1:{port}"
    command = [sys.executable, os.path.join(root, "cli.py"), "planner", "--bind", endpoint,
               "--procs", str(procs), "--rollouts", str(config.rollouts),
               "--depth", str(config.depth), "--engine", config.engine,
               "--prefetch", str(prefetch)]
    process = subprocess.Popen(command, cwd=root, stdin=subprocess.DEVNULL,
                               stdout=subprocess.DEVNULL)
    try:
        wait_ready(process, endpoint, procs)
    except BaseException:
        stop_service(process)
        raise
    return process, endpoint


def wait_ready(process, endpoint: str, procs: int, timeout_s: float = 120.0) -> None:
    """Wait until the service's ``stats`` shows ``procs`` planners ready."""
    from planner_service.client import PlannerClient, PlannerTimeout

    end = time.monotonic() + timeout_s
    with PlannerClient(endpoint, timeout_s=1.0) as client:
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"the planner service exited with {process.returncode}")
            try:
                if client.stats()["counters"]["planners_ready"] >= procs:
                    return
            except PlannerTimeout:
                pass  # not bound yet
            if time.monotonic() > end:
                raise RuntimeError(f"{procs} planners not ready within {timeout_s} s")
            time.sleep(0.1)


def stop_service(process) -> None:
    """SIGTERM (the service stops its planners), then kill if it lingers."""
    import subprocess

    if process.poll() is None:
        process.terminate()
    try:
        process.wait(timeout=15.0)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(timeout=5.0)


def cpu_seconds(pids) -> float | None:
    """CPU seconds (user + system, all threads) the processes ``pids`` used so far, from
    ``/proc``; None where there is no ``/proc``."""
    total = 0.0
    try:
        for pid in pids:
            with open(f"/proc/{pid}/stat", encoding="ascii") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None
    return total


def drive_service(endpoint: str, states, config: MCTSConfig, in_flight: int,
                  duration_s: float, cpu=list) -> tuple[float, list]:
    """Moves per second through the service at ``endpoint``: one DEALER socket keeps
    ``in_flight`` requests outstanding for ``duration_s`` (after a warm-up round), every
    reply decoded and checked as a client would. Also returns ``cpu()``'s increase per
    move over the timed window (``cpu`` returns a list of CPU-second counters or Nones)."""
    import zmq

    from planner_service import wire

    settings = wire.wire_settings(config)
    ctx = zmq.Context()
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    sent = 0

    def send() -> None:
        nonlocal sent
        sock.send(wire.plan_request(sent, states[sent % len(states)], 0, wire.MAX_DEADLINE_MS, settings,
                                    sent))
        sent += 1

    def receive() -> None:
        if not sock.poll(60_000, zmq.POLLIN):
            raise RuntimeError("the planner service stopped answering")
        reply = wire.decode_reply(sock.recv())
        if reply["kind"] != "result":
            raise RuntimeError(f"service error: {reply}")

    try:
        for _ in range(in_flight):  # warm-up: every planner answers once before the clock
            send()
        for _ in range(in_flight):
            receive()
        for _ in range(in_flight):
            send()
        done = 0
        cpu0 = cpu()
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < duration_s:
            receive()
            done += 1
            send()
        rate = done / (time.perf_counter() - t0)
        per_move = [None if a is None or b is None else (b - a) / done
                    for a, b in zip(cpu0, cpu())]
        for _ in range(in_flight):
            receive()
        return rate, per_move
    finally:
        sock.close(linger=0)
        ctx.term()


def bench_service(states, procs: int, config: MCTSConfig, duration_s: float,
                  prefetch: int = 2) -> tuple[float, list]:
    """Moves per second through a ``pi-a3c planner`` process with ``procs`` planners and
    ``prefetch``, 2 requests per planner outstanding from one client socket; and the CPU
    seconds per move of the broker's process, of the planners and of this client."""
    from planner_service.client import PlannerClient

    process, endpoint = start_service(procs, config, prefetch)
    try:
        with PlannerClient(endpoint, timeout_s=5.0) as client:
            planners = client.stats()["workers"]
        return drive_service(endpoint, states, config, 2 * procs, duration_s,
                             lambda: [cpu_seconds([process.pid]), cpu_seconds(planners),
                                      time.process_time()])
    finally:
        stop_service(process)


def in_process_rate(states, config: MCTSConfig, duration_s: float) -> float:
    """Moves per second of the planner in this process (the baseline of (d))."""
    search(states[0], 0, config, 0)  # load the compiled search outside the timing
    t0 = time.perf_counter()
    moves = 0
    while time.perf_counter() - t0 < duration_s or moves < 10:
        search(states[moves % len(states)], 0, config, moves)
        moves += 1
    return moves / (time.perf_counter() - t0)


def parallel_capacity(procs: int) -> float:
    """How many cores ``procs`` CPU-bound processes get right now: ``procs`` times one
    process's time for a fixed loop over the slowest of ``procs`` running it together (1.0
    per core when the machine is otherwise idle). Scaling figures mean little without it on
    a shared machine."""
    import subprocess

    code = ("import time\nt=time.perf_counter()\nx=0\nfor i in range(4_000_000): x+=i\n"
            "print(time.perf_counter()-t)")

    def run(n: int) -> float:
        children = [subprocess.Popen([sys.executable, "-S", "-c", code],
                                     stdout=subprocess.PIPE, text=True) for _ in range(n)]
        return max(float(c.communicate(timeout=120)[0]) for c in children)

    alone = min(run(1) for _ in range(2))
    return procs * alone / run(procs)


def print_service_section(states, max_procs: int, duration_s: float) -> None:
    """(d): moves/s through the service process for 1..max_procs planners (powers of two
    and max_procs), each against the in-process baseline and the 1-process service; the
    largest pool again without prefetch; and the Python search, whose slow moves hide the
    service's per-request cost."""
    def load() -> str:
        one, five, fifteen = os.getloadavg()
        return f"load avg {one:.2f} {five:.2f} {fifteen:.2f}"

    pools = sorted({1, max_procs, *(2 ** k for k in range(8) if 2 ** k <= max_procs)})
    # (procs, prefetch) rows: the compiled search on every pool and once without prefetch;
    # the Python search on 1 and the largest pool.
    plans = {"jit": [(p, 2) for p in pools] + [(max_procs, 1)],
             "python": [(1, 2)] + ([(max_procs, 2)] if max_procs > 1 else [])}
    for engine in ("jit", "python"):
        cfg = MCTSConfig(rollouts=75, engine=engine)
        name = "compiled" if engine == "jit" else "Python"
        print(f"  -- {name} search, 75 rollouts, depth {cfg.depth}  ({load()}; {max_procs} "
              f"CPU-bound processes get {parallel_capacity(max_procs):.2f} cores now)")
        local = in_process_rate(states, cfg, duration_s)
        print(f"  in-process, one core          {local:8.1f} moves/s  (baseline)")
        runs = plans[engine]
        one = None
        for procs, prefetch in runs:
            rate, cpu = bench_service(states, procs, cfg, duration_s, prefetch)
            one = rate if procs == 1 and one is None else one
            us = " ".join("-" if c is None else f"{1e6 * c:.0f}" for c in cpu)
            print(f"  service, {procs:2d} proc, prefetch {prefetch} {rate:8.1f} moves/s  "
                  f"x{rate / local:5.2f} of in-process, x{rate / one:5.2f} of 1 process "
                  f"(linear: x{procs}); CPU us/move broker/planners/client {us}  ({load()})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer states and repetitions")
    parser.add_argument("--max-procs", type=int, default=os.cpu_count() or 1,
                        help="largest service pool to time (default: the core count)")
    args = parser.parse_args()
    n_states, repeat, service_s = (4, 2, 2.0) if args.quick else (10, 3, 5.0)

    print(f"machine: {machine_description()}")
    states = mid_game_states(n_states, seed=0)
    print(f"states: {len(states)} mini mid-game states (steps "
          f"{sorted(s.step_count for s in states)}) from rule-based games")
    default_depth = MCTSConfig().depth
    all_cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None

    # (d) first, unpinned: the service process and its planners inherit this affinity.
    print("\n(d) service throughput: `pi-a3c planner` as its own process, one client socket "
          "with 2 requests per planner outstanding")
    print_service_section(states, args.max_procs, service_s)

    pinned = pin_to_one_core()
    print(f"\npinned to one core: {pinned}")
    # (a) the rollouts alone
    alone = [rollouts_alone_s(s, 75, 20, i) for i, s in enumerate(states)]
    alone_ms = 1000 * float(np.mean([t for t, _ in alone]))
    alone_sps = sum(n for _, n in alone) / sum(t for t, _ in alone)
    print("\n(a) rollouts alone, 75 x depth 20, bare env.step")
    print(f"  {alone_ms:8.2f} ms/move   ref {REF_ROLLOUTS_MS} ms: x{REF_ROLLOUTS_MS / alone_ms:.2f}"
          f"   ref (JSON) {REF_ROLLOUTS_JSON_MS} ms: x{REF_ROLLOUTS_JSON_MS / alone_ms:.2f}"
          f"   ({alone_sps:.0f} steps/s, {np.mean([n for _, n in alone]):.0f} steps/move)")
    kalone = [kernel_rollouts_alone_s(s, 75, 20, i) for i, s in enumerate(states)]
    kalone_ms = 1000 * float(np.mean([t for t, _ in kalone]))
    kalone_sps = sum(n for _, n in kalone) / sum(t for t, _ in kalone)
    print(f"  {kalone_ms:8.2f} ms/move through the compiled kernel: x{alone_ms / kalone_ms:.1f} "
          f"of bare env.step, ref {REF_ROLLOUTS_MS} ms: x{REF_ROLLOUTS_MS / kalone_ms:.1f}   "
          f"({kalone_sps:.0f} steps/s)")

    # (b) the whole search
    print("\n(b) whole search (selection, expansion, rollouts, back-up), mean over states")
    for depth in sorted({20, default_depth}):
        for rollouts in (75, 150):
            jit_ms, jit_sps = bench_search(
                states, MCTSConfig(rollouts=rollouts, depth=depth, engine="jit"), repeat)
            py_ms, py_sps = bench_search(
                states, MCTSConfig(rollouts=rollouts, depth=depth, engine="python"), repeat)
            line = (f"  {rollouts:3d} rollouts, depth {depth:2d}: compiled {jit_ms:7.3f} ms/move "
                    f"({jit_sps:9.0f} steps/s)   python {py_ms:7.2f} ms/move "
                    f"({py_sps:7.0f} steps/s)   python/compiled x{py_ms / jit_ms:.1f}")
            if depth == 20 and rollouts == 75:
                verdict = "met" if jit_ms < TARGET_MS else "NOT met"
                line += (f"\n      python search x{py_ms / alone_ms:.2f} of (a); compiled: "
                         f"target {TARGET_MS} ms {verdict} ({jit_ms / TARGET_MS:.3f} of it)")
            print(line)

    # (c) rule-based rollouts
    few = states[:1] if args.quick else states[:3]
    print("\n(c) 75 rollouts, depth 20, rule-based rollouts")
    for engine, agent in (("python", "rule-based-py"), ("jit", "rule-based, compiled")):
        rb = [best_of(lambda s=s: search(s, 0, MCTSConfig(rollouts=75, depth=20, engine=engine,
                                                          rollout_policy="rule-based"), 0), 1)
              for s in few]
        rb_s = float(np.mean(rb))
        print(f"  {engine:<6} search ({agent}): {rb_s:.4f} s/move   "
              f"ref {REF_RULE_BASED_S} s: x{REF_RULE_BASED_S / rb_s:.2f}")
    if all_cores is not None:
        os.sched_setaffinity(0, all_cores)


if __name__ == "__main__":
    main()
