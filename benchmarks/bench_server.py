"""Parameter-server speed: gradient applications per second from several pushing processes over
loopback TCP, and push/pull round-trip latency, with the paper's network size.

    .venv/bin/python benchmarks/bench_server.py [--pushers 1,2,4] [--seconds 5] [--rounds 200]

The weights are those of ``workers.model`` (the paper's network on the 8x8 Mini board, about
300k float32 parameters) when it is importable, else tensors of the same shapes. The server runs
in its own process; each pusher process loops ``push(version, grads) -> weights`` as fast as it
can, as an A3C worker with an instant environment would. The baseline, measured in the same run,
is a bare local Adam step on the same number of parameters, and a bare ZeroMQ echo of the same
payload: the ratios say how much of an update is the optimiser, the server's other work
(validate, snapshot, encode) and the transport. In-process figures are the best of 5 batches
(``benchmarks/common.py``); multi-process figures are wall-clock medians (and minima), as a
worker sees them. Figures are printed, never rounded up.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_description, per_call_us  # noqa: E402  (benchmarks/common.py)


def paper_weights() -> tuple[dict[str, np.ndarray], str]:
    """The network's initial weights, or stand-ins of the same shapes."""
    try:
        from workers.model import initial_weights
        return initial_weights(8), "workers.model (8x8)"
    except ImportError:
        rng = np.random.default_rng(0)
        shapes = {"conv.0.weight": (32, 28, 3, 3), "conv.0.bias": (32,)}
        for i in (2, 4, 6):
            shapes.update({f"conv.{i}.weight": (32, 32, 3, 3), f"conv.{i}.bias": (32,)})
        shapes.update({"dense.weight": (128, 32 * 8 * 8), "dense.bias": (128,),
                       "actor.weight": (6, 128), "actor.bias": (6,),
                       "critic.weight": (1, 128), "critic.bias": (1,)})
        return ({k: (0.01 * rng.standard_normal(s)).astype(np.float32)
                 for k, s in shapes.items()}, "stand-in shapes (workers.model missing)")


def bare_adam_step_s(num_params: int, steps: int = 300) -> dict[str, float]:
    """Seconds per local Adam step over one flat vector (the server's way) and per tensor."""
    import torch
    from parameter_server.server import _make_adam

    torch.set_num_threads(1)  # as the server runs it (see ParameterServer.serve_forever)
    out = {}
    flat = torch.nn.Parameter(torch.zeros(num_params))
    flat.grad = torch.randn(num_params) * 1e-3
    opt = _make_adam(flat, 1e-4, 1e-5, 1e-5)
    for _ in range(20):
        opt.step()
    # Best of 5 batches: on a shared machine the least-disturbed batch is the step's cost.
    out["flat"] = per_call_us(opt.step, calls=steps // 5, repeat=5) / 1e6
    out["flat_fused"] = float(opt.defaults.get("fused") or False)
    weights, _ = paper_weights()
    params = [torch.nn.Parameter(torch.tensor(w)) for w in weights.values()]
    for p in params:
        p.grad = torch.randn_like(p) * 1e-3
    opt2 = torch.optim.Adam(params, lr=1e-4, eps=1e-5, weight_decay=1e-5)
    for _ in range(5):
        opt2.step()
    out["per_tensor_default"] = per_call_us(opt2.step, calls=max(4, steps // 50),
                                            repeat=5) / 1e6
    return out


def handle_cost_s(weights: dict[str, np.ndarray], rounds: int = 300) -> float:
    """Seconds of server work per push without any transport: decode and validate 1.2 MB,
    Adam step, weights snapshot, encode the reply (the ceiling on updates/s of one core)."""
    import torch
    from parameter_server import protocol as P
    from parameter_server.server import ParameterServer

    server = ParameterServer(weights, "tcp://127.0.0.1:*", None, None)
    torch.set_num_threads(1)
    try:
        grads = {k: np.full(v.shape, 1e-3, np.float32) for k, v in weights.items()}
        # As received: every buffer its own bytes object (recv copies nothing further).
        frames = [f.tobytes() if isinstance(f, np.ndarray) else f
                  for f in P.encode_push(1, "a3c", "bench", 0, grads)]
        for _ in range(20):
            server.handle(frames)
        # base 0 keeps the pusher behind, so every reply carries the weights.
        return per_call_us(lambda: server.handle(frames), calls=max(1, rounds // 5),
                           repeat=5) / 1e6
    finally:
        server.close()


def _echo(nbytes: int, q: mp.Queue) -> None:
    import zmq
    sock = zmq.Context.instance().socket(zmq.ROUTER)
    sock.setsockopt(zmq.LINGER, 0)
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    q.put(f"tcp://127.0.0.1:{port}")
    payload = np.zeros(nbytes // 4, np.float32)
    while True:
        if not sock.poll(30_000):
            return  # bounded: the parent is gone
        msg = sock.recv_multipart(copy=False)
        if len(msg) == 2 and bytes(msg[1]) == b"quit":
            return
        sock.send_multipart([msg[0], payload], copy=False)


def bare_transport_s(num_params: int, rounds: int) -> float:
    """Round trip of a raw ZeroMQ echo over loopback TCP: one buffer of the weights' size up,
    one down, nothing else (the transport floor of a push that gets weights back)."""
    import zmq
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_echo, args=(num_params * 4, q), daemon=True)
    proc.start()
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(q.get(timeout=120))
    grads = np.ones(num_params, np.float32)
    times = []
    try:
        for i in range(rounds + 10):
            t0 = time.perf_counter()
            sock.send(grads, copy=False)
            if not sock.poll(30_000):
                raise TimeoutError("echo process did not answer")
            sock.recv(copy=False)
            if i >= 10:
                times.append(time.perf_counter() - t0)
    finally:
        sock.send(b"quit")
        proc.join(timeout=30)
        sock.close()
    return statistics.median(times), min(times)


def _serve(weights: dict[str, np.ndarray], q: mp.Queue, stop: mp.Event) -> None:
    from parameter_server.server import ParameterServer
    server = ParameterServer(weights, "tcp://127.0.0.1:*", None, None)
    q.put(server.endpoint)
    server.serve_forever(stop_event=stop)
    server.close()


def _push_loop(endpoint: str, index: int, start_at: float, stop_at: float, q: mp.Queue) -> None:
    from parameter_server.client import ServerClient
    with ServerClient(endpoint, "a3c", f"bench-{index}", timeout_s=30) as c:
        w = c.register()
        rng = np.random.default_rng(index)
        grads = {k: (1e-3 * rng.standard_normal(v.shape)).astype(np.float32)
                 for k, v in w.weights.items()}
        version, count, lags = w.version, 0, []
        while time.time() < start_at:  # every pusher starts together
            time.sleep(0.001)
        while time.time() < stop_at:
            r = c.push(version, grads, frames=1)
            lags.append(r.version - 1 - version)  # updates by others between our pull and push
            version = r.version
            count += 1
    q.put((count, float(np.mean(lags)) if lags else 0.0))


def throughput(weights, pushers: int, seconds: float) -> dict[str, float]:
    """Updates/s the server sustains from ``pushers`` processes pushing back to back."""
    ctx = mp.get_context("spawn")
    q, stop = ctx.Queue(), ctx.Event()
    server = ctx.Process(target=_serve, args=(weights, q, stop), daemon=True)
    server.start()
    endpoint = q.get(timeout=120)
    # Generous start margin: each spawned pusher imports numpy and pyzmq on a busy machine.
    start_at = time.time() + 3.0 + 0.5 * pushers
    stop_at = start_at + seconds
    procs = [ctx.Process(target=_push_loop, args=(endpoint, i, start_at, stop_at, q),
                         daemon=True) for i in range(pushers)]
    for p in procs:
        p.start()
    results = [q.get(timeout=seconds + 120) for _ in procs]
    for p in procs:
        p.join(timeout=30)
    stop.set()
    server.join(timeout=30)
    if server.is_alive():
        server.kill()
    total = sum(c for c, _ in results)
    return {"updates_per_s": total / seconds, "updates": total,
            "mean_lag": float(np.mean([lag for _, lag in results]))}


def latency(weights, rounds: int) -> dict[str, float]:
    """One client alone: push (weights come back) + an up-to-date pull, and a full pull."""
    ctx = mp.get_context("spawn")
    q, stop = ctx.Queue(), ctx.Event()
    server = ctx.Process(target=_serve, args=(weights, q, stop), daemon=True)
    server.start()
    endpoint = q.get(timeout=120)
    from parameter_server.client import ServerClient
    push_pull, full_pull = [], []
    try:
        with ServerClient(endpoint, "a3c", "latency", timeout_s=30) as c:
            w = c.register()
            grads = {k: np.full(v.shape, 1e-3, np.float32) for k, v in w.weights.items()}
            version = w.version
            for i in range(rounds + 10):
                t0 = time.perf_counter()
                r = c.push(version, grads, frames=1)
                assert c.pull(r.version) is None
                t1 = time.perf_counter()
                c.pull(-1)
                t2 = time.perf_counter()
                version = r.version
                if i >= 10:  # warm-up rounds are not counted
                    push_pull.append(t1 - t0)
                    full_pull.append(t2 - t1)
    finally:
        stop.set()
        server.join(timeout=30)
        if server.is_alive():
            server.kill()
    q_ = statistics.quantiles
    return {"push_pull_p50_ms": 1e3 * statistics.median(push_pull),
            "push_pull_min_ms": 1e3 * min(push_pull),
            "push_pull_p90_ms": 1e3 * q_(push_pull, n=10)[-1],
            "pull_weights_p50_ms": 1e3 * statistics.median(full_pull)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pushers", default="1,2,4", help="pusher process counts to measure")
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds per measurement")
    parser.add_argument("--rounds", type=int, default=200, help="latency round trips")
    args = parser.parse_args()
    weights, source = paper_weights()
    n = sum(w.size for w in weights.values())
    print(f"machine: {machine_description()}")
    print(f"weights: {source}, {len(weights)} tensors, {n} parameters "
          f"({n * 4 / 1e6:.2f} MB float32)")
    adam = bare_adam_step_s(n)
    print(f"bare local Adam step, flat vector (fused={bool(adam['flat_fused'])}): "
          f"{adam['flat'] * 1e3:.3f} ms = {1 / adam['flat']:.0f} steps/s; per-tensor default "
          f"Adam: {adam['per_tensor_default'] * 1e3:.3f} ms")
    handle = handle_cost_s(weights)
    print(f"server work per push, in-process, no transport: {handle * 1e3:.3f} ms "
          f"(ceiling {1 / handle:.0f} updates/s on one core); ratio to bare Adam step = "
          f"{handle / adam['flat']:.2f}")
    bare, bare_min = bare_transport_s(n, args.rounds)
    print(f"bare ZeroMQ echo over loopback TCP, {n * 4 / 1e6:.2f} MB up + down: p50 "
          f"{bare * 1e3:.3f} ms, min {bare_min * 1e3:.3f} ms")
    lat = latency(weights, args.rounds)
    print(f"latency, 1 client: push (weights back) + up-to-date pull p50 "
          f"{lat['push_pull_p50_ms']:.3f} ms, p90 {lat['push_pull_p90_ms']:.3f} ms, "
          f"min {lat['push_pull_min_ms']:.3f} ms; "
          f"full weights pull p50 {lat['pull_weights_p50_ms']:.3f} ms; "
          f"ratio push+pull / bare Adam step = {lat['push_pull_p50_ms'] / 1e3 / adam['flat']:.1f}, "
          f"p50 / (bare echo p50 + server work per push) = "
          f"{lat['push_pull_p50_ms'] / 1e3 / (bare + handle):.2f}, min / (echo min + work) = "
          f"{lat['push_pull_min_ms'] / 1e3 / (bare_min + handle):.2f}")
    for k in [int(x) for x in args.pushers.split(",") if x.strip()]:
        r = throughput(weights, k, args.seconds)
        print(f"throughput, {k} pusher process(es): {r['updates_per_s']:.0f} updates/s "
              f"({r['updates']} in {args.seconds:g} s, mean policy lag {r['mean_lag']:.2f}); "
              f"ratio to bare Adam steps/s = {r['updates_per_s'] * adam['flat']:.3f}; "
              f"target 1000/s {'met' if r['updates_per_s'] >= 1000 else 'NOT met'}")
    print(f"load average at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
