"""Parameter-server speed: gradient applications per second from several pushing processes over
loopback TCP, in both push modes, the server's work per push stage by stage, and push/pull
round-trip latency, with the paper's network size.

    .venv/bin/python benchmarks/bench_server.py [--pushers 1,2,4] [--seconds 5] [--rounds 200]
                                                [--modes weights,ack] [--transport tcp|ipc]

The weights are those of ``workers.model`` (the paper's network on the 8x8 Mini board, about
300k float32 parameters) when it is importable, else tensors of the same shapes. Two push modes:

- "push with weights back": ``push(version, grads) -> new weights`` (1.2 MB up, 1.2 MB back),
  what an A3C worker does after every update;
- "push only": ``push(version, grads, want_weights=False) -> ack`` (1.2 MB up, ~60 bytes back);
  such a pusher keeps the weights it registered with, so its policy lag grows without bound
  (the server keeps no staleness bound by default): this mode measures the server's capacity
  to apply gradients, not a training regime.

The server runs in its own process; each pusher process loops as fast as it can through
``ServerClient`` with gradients as a worker has them (one flat vector that the backward wrote
into, `workers.model.FlatGradients`, pushed as it is without a packing copy), as an
A3C worker with an instant environment would. Baselines measured in the same run: a bare local
Adam step on the same number of parameters; a bare ZeroMQ echo of the same payloads; and, for
every throughput figure, a bare ZeroMQ server (no protocol: receive one 1.2 MB frame, the fused
Adam kernel, reply with an ack or a snapshot of the weights) driven by bare pushers (send one
prepared frame, wait for the reply): the floor that transport and the optimiser leave on this
machine. The ratios say how much of an update is the optimiser, the server's other work and the
transport. In-process figures are the best of 5 batches (``benchmarks/common.py``);
multi-process figures are wall-clock medians (and minima), as a worker sees them; CPU per update
is each process's CPU time (its ZeroMQ I/O thread included) over the measured window divided by
the updates in it. Figures are printed, never rounded up.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any, Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_description, per_call_us  # noqa: E402  (benchmarks/common.py)

MODES = {"weights": "push with weights back", "ack": "push only"}
IPC_DIR = Path(tempfile.gettempdir())


def address(transport: str) -> str:
    """A fresh address to bind: loopback TCP on a free port (the issue's setting), or an
    ipc:// (Unix domain socket) path, the alternative for processes on one host."""
    if transport == "tcp":
        return "tcp://127.0.0.1:*"
    return f"ipc://{IPC_DIR / ('pi-a3c-bench-' + uuid.uuid4().hex[:12])}"


def _bound(sock: Any, bind: str) -> str:
    sock.bind(bind)
    return sock.getsockopt_string(__import__("zmq").LAST_ENDPOINT)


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


def _us(fn: Callable[[], Any], calls: int) -> float:
    return per_call_us(fn, calls=max(1, calls // 5), repeat=5)


def bare_adam_step_us(num_params: int, steps: int = 300) -> dict[str, float]:
    """Microseconds per local Adam step over one flat vector: ``optimizer.step()`` (what the
    server did before), the fused kernel called directly (what it does now), and torch's default
    per-tensor Adam for comparison."""
    import torch
    from parameter_server.server import _make_adam

    torch.set_num_threads(1)  # as the server runs it (see ParameterServer.serve_forever)
    out: dict[str, float] = {}
    flat = torch.nn.Parameter(torch.zeros(num_params))
    flat.grad = torch.randn(num_params) * 1e-3
    opt = _make_adam(flat, 1e-4, 1e-5, 1e-5)
    for _ in range(20):
        opt.step()
    out["step"] = _us(opt.step, steps)
    out["fused"] = float(opt.defaults.get("fused") or False)
    state, group, data = opt.state[flat], opt.param_groups[0], flat.detach()

    def kernel() -> None:
        state["step"] += 1
        torch._fused_adam_([data], [flat.grad], [state["exp_avg"]], [state["exp_avg_sq"]], [],
                           [state["step"]], amsgrad=False, lr=group["lr"], beta1=0.9,
                           beta2=0.999, weight_decay=group["weight_decay"], eps=group["eps"],
                           maximize=False)
    out["kernel"] = _us(kernel, steps) if out["fused"] else float("nan")
    # The public alternative without the fused kernel: foreach (multi-tensor) over the vector.
    opt_fe = torch.optim.Adam([flat], lr=1e-4, eps=1e-5, weight_decay=1e-5, foreach=True)
    for _ in range(5):
        opt_fe.step()
    out["foreach"] = _us(opt_fe.step, max(20, steps // 5))
    weights, _ = paper_weights()
    params = [torch.nn.Parameter(torch.tensor(w)) for w in weights.values()]
    for p in params:
        p.grad = torch.randn_like(p) * 1e-3
    opt2 = torch.optim.Adam(params, lr=1e-4, eps=1e-5, weight_decay=1e-5)
    for _ in range(5):
        opt2.step()
    out["per_tensor"] = _us(opt2.step, max(20, steps // 10))
    return out


def _as_received(frames: list[Any]) -> list[Any]:
    """Frames as the server's ROUTER hands them over: buffers in writable memory of their own
    (a received ``zmq.Frame`` is writable; ``bytearray`` stands in for it here)."""
    return [bytearray(f.tobytes()) if isinstance(f, np.ndarray) else f for f in frames]


def server_stages_us(weights: dict[str, np.ndarray], rounds: int = 300) -> dict[str, float]:
    """Microseconds of the server's work per push without any transport: the whole of
    ``ParameterServer.handle`` in each mode (best of 5 batches), and its stages timed one
    after the other in the server's own order (median per stage), so each stage meets the
    caches as the previous one left them: Adam's 4.8 MB of state pushes the received 1.2 MB
    out of the core's cache, and the NaN/Inf sum then reads it from further away."""
    import torch
    from parameter_server import protocol as P
    from parameter_server.server import ParameterServer

    server = ParameterServer(weights, "tcp://127.0.0.1:*", None, None)
    torch.set_num_threads(1)
    try:
        grads = {k: np.full(v.shape, 1e-3, np.float32) for k, v in weights.items()}
        # base 0 keeps the pusher behind, so every "weights" reply carries the weights.
        # The server's own epoch: a push of another epoch is refused before any Adam step.
        with_w = _as_received(P.encode_push(1, "a3c", "bench", 0, grads, epoch=server.epoch))
        ack = _as_received(P.encode_push(1, "a3c", "bench", 0, grads, want_weights=False,
                                         epoch=server.epoch))
        for _ in range(20):
            server.handle(with_w)
            server.handle(ack)
        out = {"handle_weights": _us(lambda: server.handle(with_w), rounds),
               "handle_ack": _us(lambda: server.handle(ack), rounds)}
        layout = server.wire_layout
        names = ("decode", "finite", "gradient_view", "adam", "bookkeeping", "snapshot",
                 "encode_weights", "encode_ack")
        times: dict[str, list[int]] = {k: [] for k in names}
        clock = time.perf_counter_ns
        for _ in range(rounds):
            t0 = clock()
            req = P.decode_request(ack, layout)
            t1 = clock()
            P.all_finite(req.flat)  # again, now warm: the sum's own cost, inside decode
            t2 = clock()
            grad = server._gradient(req.grads, req.flat)
            t3 = clock()
            server._step(grad)
            server.version += 1
            t4 = clock()
            server.stats.record_push(req.role, req.worker_id, 0, True)
            server._record_episodes(req.role, req.worker_id, req.frames, req.episodes)
            t5 = clock()
            snap = server._weights_snapshot()
            t6 = clock()
            P.encode_push_reply(req.seq, True, None, server.version, snap)
            t7 = clock()
            P.encode_push_reply(req.seq, True, None, server.version)
            t8 = clock()
            for key, a, b in zip(names, (t0, t1, t2, t3, t4, t5, t6, t7),
                                 (t1, t2, t3, t4, t5, t6, t7, t8)):
                times[key].append(b - a)
        out.update({k: statistics.median(v) / 1e3 for k, v in times.items()})
        return out
    finally:
        server.close()


def adam_paths_us(weights: dict[str, np.ndarray], rounds: int = 300,
                  batches: int = 15) -> dict[str, float]:
    """The server's whole work per push (``ParameterServer.handle``, both push modes) with
    each way of making the Adam step: the private fused kernel called directly, and the
    public ``optimizer.step()`` of the fused Adam over the flat parameter. Batches of the two
    alternate, so both see the same load; each figure is the median over the batches, and
    the saving is what the direct call spares as a share of the server's work with it."""
    import torch
    from parameter_server import protocol as P
    from parameter_server.server import ParameterServer

    grads = {k: np.full(v.shape, 1e-3, np.float32) for k, v in weights.items()}
    servers = {path: ParameterServer(weights, "tcp://127.0.0.1:*", None, None)
               for path in ("direct", "step")}
    torch.set_num_threads(1)
    servers["step"]._direct_adam = False  # the public path, as when the kernel is absent
    frames = {path: (_as_received(P.encode_push(1, "a3c", "bench", 0, grads, epoch=sv.epoch)),
                     _as_received(P.encode_push(1, "a3c", "bench", 0, grads,
                                                want_weights=False, epoch=sv.epoch)))
              for path, sv in servers.items()}
    times: dict[str, list[float]] = {f"{path}_{mode}": [] for path in servers
                                     for mode in ("weights", "ack")}
    try:
        for path, server in servers.items():
            for _ in range(20):
                for f in frames[path]:
                    server.handle(f)
        calls = max(1, rounds // 5)
        for _ in range(batches):
            for path, server in servers.items():
                with_w, ack = frames[path]
                times[f"{path}_weights"].append(
                    per_call_us(lambda: server.handle(with_w), calls, repeat=1))
                times[f"{path}_ack"].append(
                    per_call_us(lambda: server.handle(ack), calls, repeat=1))
        # Every push was applied (none refused, e.g. for another epoch).
        assert all(sv.stats.updates == sv.version > 0 for sv in servers.values())
    finally:
        for server in servers.values():
            server.close()
    out = {k: statistics.median(v) for k, v in times.items()}
    out["direct_is_fused_kernel"] = float(servers["direct"]._direct_adam)
    return out


def client_costs_us(weights: dict[str, np.ndarray], rounds: int = 300) -> dict[str, float]:
    """Microseconds a pusher spends per push in the protocol (no transport): packing its named
    gradients into one buffer, and decoding a weights reply into writable arrays."""
    from parameter_server import protocol as P
    from parameter_server.client import _writable

    grads = {k: np.full(v.shape, 1e-3, np.float32) for k, v in weights.items()}
    layout = P.TensorLayout(P.spec_of(weights).items())
    reply = _as_received(P.encode_push_reply(1, True, None, 5, grads))

    def decode() -> None:
        _writable(P.decode_reply(reply, layout).weights)
    return {"pack": _us(lambda: P.encode_push(1, "a3c", "bench", 0, grads), rounds),
            "decode_copy": _us(decode, rounds)}


def _echo(nbytes_back: int, q: mp.Queue, bind: str) -> None:
    import zmq
    sock = zmq.Context.instance().socket(zmq.ROUTER)
    sock.setsockopt(zmq.LINGER, 0)
    q.put(_bound(sock, bind))
    payload = np.zeros(max(nbytes_back // 4, 1), np.float32) if nbytes_back else b"ok"
    while True:
        if not sock.poll(30_000):
            return  # bounded: the parent is gone
        msg = sock.recv_multipart(copy=False)
        if len(msg) == 2 and bytes(msg[1]) == b"quit":
            return
        sock.send_multipart([msg[0], payload], copy=False)


def bare_transport_s(num_params: int, rounds: int, back: bool,
                     transport: str = "tcp") -> tuple[float, float]:
    """Round trip (p50, min) of a raw ZeroMQ echo over loopback TCP: one buffer of the weights'
    size up, and the same back (``back``) or two bytes: the transport floor of each mode."""
    import zmq
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_echo, args=(num_params * 4 if back else 0, q,
                                           address(transport)), daemon=True)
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


class _Start:
    """Start line shared with the benchmark's processes: each says it is ready, then all wait
    for ``go``, after which ``window`` holds the measured interval (time.time() start, stop).
    A fixed start delay is not enough on a loaded machine: a spawned process that imports
    torch can take longer than any margin, and then pushes only part of the window."""

    def __init__(self, ctx: Any) -> None:
        self.ready, self.results = ctx.Queue(), ctx.Queue()
        self.go, self.stop = ctx.Event(), ctx.Event()
        self.window = ctx.Array("d", 2)

    def wait_for_go(self) -> tuple[float, float]:
        if not self.go.wait(300):
            raise TimeoutError("the benchmark never gave the start signal")
        return self.window[0], self.window[1]

    def release(self, count: int, seconds: float, timeout_s: float = 300.0) -> None:
        """Wait until ``count`` processes said ready, then open the window shortly after."""
        for _ in range(count):
            self.ready.get(timeout=timeout_s)
        start = time.time() + 0.3
        self.window[0], self.window[1] = start, start + seconds
        self.go.set()


def _serve(weights: dict[str, np.ndarray], bind: str, line: _Start | None,
           q: mp.Queue | None = None, stop: Any = None) -> None:
    """The real server; with a start ``line`` it reports its CPU time and the updates it
    applied within the window (it serves all along: pushers register before the start)."""
    from parameter_server.server import ParameterServer
    server = ParameterServer(weights, bind, None, None)
    if line is None:
        assert q is not None
        q.put(server.endpoint)
        server.serve_forever(stop_event=stop)
        server.close()
        return
    line.ready.put(server.endpoint)
    server.serve_forever(stop_event=line.go)
    start, end = line.window[0], line.window[1]
    server.serve_forever(stop_event=line.stop, duration_s=max(0.0, start - time.time()))
    cpu0, v0 = time.process_time(), server.version
    server.serve_forever(stop_event=line.stop, duration_s=max(0.0, end - time.time()))
    line.results.put(("server", time.process_time() - cpu0, server.version - v0))
    server.serve_forever(stop_event=line.stop)
    server.close()


def _bare_serve(num_params: int, want_weights: bool, bind: str, line: _Start) -> None:
    """The floor: receive a raw gradient frame, the fused Adam kernel on it, reply (an ack, or
    a fresh snapshot of the weights sent without a copy). No header, no validation, no stats."""
    import torch
    import zmq
    torch.set_num_threads(1)
    sock = zmq.Context.instance().socket(zmq.ROUTER)
    sock.setsockopt(zmq.LINGER, 0)
    endpoint = _bound(sock, bind)
    p = torch.nn.Parameter(torch.zeros(num_params))
    p.grad = torch.zeros(num_params)
    opt = torch.optim.Adam([p], lr=1e-4, eps=1e-5, weight_decay=1e-5, fused=True)
    opt.step()  # creates the state the kernel call uses
    state, data = opt.state[p], p.detach()
    line.ready.put(endpoint)
    window = line.wait_for_go()
    cpu0: float | None = None
    v0: int | None = None
    version = 0
    while not line.stop.is_set():
        now = time.time()
        if cpu0 is None and now >= window[0]:
            cpu0, v0 = time.process_time(), version
        if cpu0 is not None and v0 is not None and now >= window[1]:
            line.results.put(("server", time.process_time() - cpu0, version - v0))
            v0 = None
        if not sock.poll(100):
            continue
        while True:
            try:
                msg = sock.recv_multipart(flags=zmq.NOBLOCK, copy=False)
            except zmq.Again:
                break
            grad = torch.frombuffer(msg[1].buffer, dtype=torch.float32)
            state["step"] += 1
            torch._fused_adam_([data], [grad], [state["exp_avg"]], [state["exp_avg_sq"]], [],
                               [state["step"]], amsgrad=False, lr=1e-4, beta1=0.9, beta2=0.999,
                               weight_decay=1e-5, eps=1e-5, maximize=False)
            version += 1
            if want_weights:
                sock.send_multipart([msg[0], data.numpy().copy()], copy=False)
            else:
                sock.send_multipart([msg[0], b"ack"])
    sock.close()


def _worker_gradients(weights, rng: np.random.Generator):
    """Gradients shaped like ``weights`` as a worker pushes them: one flat float32 vector in
    the weights' order (what `workers.model.FlatGradients` gives), as a protocol ``Packed``."""
    from parameter_server.protocol import Packed, layout_of_shapes

    layout = layout_of_shapes(tuple((k, tuple(v.shape)) for k, v in weights.items()))
    return Packed(layout, (1e-3 * rng.standard_normal(layout.size)).astype(np.float32))


def _push_loop(endpoint: str, index: int, want_weights: bool, line: _Start) -> None:
    from parameter_server.client import ServerClient
    with ServerClient(endpoint, "a3c", f"bench-{index}", timeout_s=30) as c:
        w = c.register()
        grads = _worker_gradients(w.weights, np.random.default_rng(index))
        version, count, lags = w.version, 0, []
        line.ready.put(index)
        start, end = line.wait_for_go()
        while time.time() < start:  # every pusher starts together
            time.sleep(0.001)
        cpu0 = time.process_time()
        while time.time() < end:
            r = c.push(version, grads, frames=1, want_weights=want_weights)
            lags.append(r.version - 1 - version)  # updates by others since our weights
            if r.weights is not None:
                version = r.version
            count += 1
        cpu = time.process_time() - cpu0
    line.results.put(("pusher", cpu, count, float(np.mean(lags)) if lags else 0.0))


def _bare_push_loop(endpoint: str, num_params: int, line: _Start) -> None:
    import zmq
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    grads = np.full(num_params, 1e-3, np.float32)
    count = 0
    line.ready.put(0)
    start, end = line.wait_for_go()
    while time.time() < start:
        time.sleep(0.001)
    cpu0 = time.process_time()
    while time.time() < end:
        sock.send(grads, copy=False)
        if not sock.poll(30_000):
            raise TimeoutError("bare server did not answer")
        sock.recv_multipart(copy=False)
        count += 1
    cpu = time.process_time() - cpu0
    sock.close()
    line.results.put(("pusher", cpu, count, 0.0))


def throughput(weights: dict[str, np.ndarray], pushers: int, seconds: float, mode: str,
               bare: bool, transport: str = "tcp") -> dict[str, float]:
    """Updates/s the server (or, with ``bare``, the floor server) sustains from ``pushers``
    processes pushing back to back in ``mode``, and CPU per update of server and pushers."""
    ctx = mp.get_context("spawn")
    line = _Start(ctx)
    n = sum(w.size for w in weights.values())
    want = mode == "weights"
    if bare:
        server = ctx.Process(target=_bare_serve, args=(n, want, address(transport), line),
                             daemon=True)
    else:
        server = ctx.Process(target=_serve, args=(weights, address(transport), line),
                             daemon=True)
    server.start()
    endpoint = line.ready.get(timeout=300)
    if bare:
        procs = [ctx.Process(target=_bare_push_loop, args=(endpoint, n, line), daemon=True)
                 for _ in range(pushers)]
    else:
        procs = [ctx.Process(target=_push_loop, args=(endpoint, i, want, line), daemon=True)
                 for i in range(pushers)]
    for p in procs:
        p.start()
    try:
        line.release(pushers, seconds)
        results = [line.results.get(timeout=seconds + 120) for _ in range(pushers + 1)]
    finally:
        line.go.set()  # never leave a child waiting
        for p in procs:
            p.join(timeout=30)
        line.stop.set()
        server.join(timeout=30)
        for proc in (*procs, server):
            if proc.is_alive():
                proc.kill()
    pushed = [r for r in results if r[0] == "pusher"]
    (_, server_cpu, server_updates), = [r for r in results if r[0] == "server"]
    total = sum(r[2] for r in pushed)
    return {"updates_per_s": total / seconds, "updates": total,
            "mean_lag": float(np.mean([r[3] for r in pushed])),
            "server_cpu_ms": 1e3 * server_cpu / max(server_updates, 1),
            "pusher_cpu_ms": 1e3 * sum(r[1] for r in pushed) / max(total, 1)}


def latency(weights: dict[str, np.ndarray], rounds: int,
            transport: str = "tcp") -> dict[str, dict[str, float]]:
    """One client alone: push with weights back; push only; push only then a PULL of the new
    weights (the push + pull round trip); a full weights pull alone. Milliseconds."""
    ctx = mp.get_context("spawn")
    q, stop = ctx.Queue(), ctx.Event()
    server = ctx.Process(target=_serve, args=(weights, address(transport), None, q, stop),
                         daemon=True)
    server.start()
    endpoint = q.get(timeout=300)
    from parameter_server.client import ServerClient
    times: dict[str, list[float]] = {"push_weights": [], "push_ack": [], "push_pull": [],
                                     "pull": []}
    try:
        with ServerClient(endpoint, "a3c", "latency", timeout_s=30) as c:
            w = c.register()
            grads = _worker_gradients(w.weights, np.random.default_rng(0))
            held = w.version  # the version of the weights this client holds
            for i in range(rounds + 10):
                t0 = time.perf_counter()
                r = c.push(held, grads, frames=1)
                t1 = time.perf_counter()
                assert r.weights is not None
                held = r.version
                a = c.push(held, grads, frames=1, want_weights=False)
                t2 = time.perf_counter()
                assert a.weights is None
                b = c.push(held, grads, frames=1, want_weights=False)
                fresh = c.pull(held)
                t3 = time.perf_counter()
                assert fresh is not None and fresh.version == b.version
                held = fresh.version
                c.pull(-1)
                t4 = time.perf_counter()
                if i >= 10:  # warm-up rounds are not counted
                    for key, dt in (("push_weights", t1 - t0), ("push_ack", t2 - t1),
                                    ("push_pull", t3 - t2), ("pull", t4 - t3)):
                        times[key].append(dt)
    finally:
        stop.set()
        server.join(timeout=30)
        if server.is_alive():
            server.kill()
    return {key: {"p50": 1e3 * statistics.median(ts), "min": 1e3 * min(ts),
                  "p90": 1e3 * statistics.quantiles(ts, n=10)[-1]} for key, ts in times.items()}


def _versions() -> str:
    import torch
    import zmq
    return f"torch {torch.__version__}, pyzmq {zmq.__version__} (libzmq {zmq.zmq_version()})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pushers", default="1,2,4", help="pusher process counts to measure")
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds per measurement")
    parser.add_argument("--rounds", type=int, default=200, help="latency round trips")
    parser.add_argument("--transport", choices=("tcp", "ipc"), default="tcp",
                        help="loopback TCP (the issue's setting) or ipc:// (Unix sockets)")
    parser.add_argument("--adam-only", action="store_true",
                        help="stop after the in-process figures and the Adam-path comparison")
    parser.add_argument("--modes", default="weights,ack",
                        help="push modes to measure: weights (weights back), ack (push only)")
    args = parser.parse_args()
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    for m in modes:
        if m not in MODES:
            parser.error(f"unknown mode {m!r}; choose from {', '.join(MODES)}")
    weights, source = paper_weights()
    n = sum(w.size for w in weights.values())
    mb = n * 4 / 1e6
    print(f"machine: {machine_description()}; {_versions()}")
    print(f"weights: {source}, {len(weights)} tensors, {n} parameters ({mb:.2f} MB float32)")

    adam = bare_adam_step_us(n)
    print(f"bare local Adam step, flat vector, 1 thread (fused={bool(adam['fused'])}): "
          f"optimizer.step() {adam['step']:.1f} us = {1e6 / adam['step']:.0f} steps/s; the "
          f"fused kernel called directly {adam['kernel']:.1f} us "
          f"({adam['kernel'] / adam['step']:.2f}x step()); foreach step() "
          f"{adam['foreach']:.1f} us; per-tensor default Adam {adam['per_tensor']:.1f} us")
    st = server_stages_us(weights)
    print("server work per push, in-process, no transport:")
    for mode in ("weights", "ack"):
        h = st[f"handle_{mode}"]
        print(f"  {MODES[mode]:24s} {h:7.1f} us, best of 5 batches (ceiling {1e6 / h:.0f} "
              f"updates/s on one core); ratio to the direct Adam kernel "
              f"{h / adam['kernel']:.2f}")
    staged_w = sum(st[k] for k in ("decode", "gradient_view", "adam", "bookkeeping",
                                   "snapshot", "encode_weights"))
    staged_a = sum(st[k] for k in ("decode", "gradient_view", "adam", "bookkeeping",
                                   "encode_ack"))
    print(f"  stages in the server's order, median of each: decode + validate "
          f"{st['decode']:.1f} us (the NaN/Inf sum alone, on data already in cache: "
          f"{st['finite']:.1f} us); gradient as a tensor {st['gradient_view']:.1f} us; Adam "
          f"{st['adam']:.1f} us; stats {st['bookkeeping']:.1f} us; weights snapshot "
          f"{st['snapshot']:.1f} us (weights back only, once per version); encode the reply "
          f"{st['encode_weights']:.1f} us with weights, {st['encode_ack']:.1f} us ack; sum "
          f"{staged_w:.1f} us with weights back, {staged_a:.1f} us push only")
    ab = adam_paths_us(weights)
    print("server work per push by Adam path (medians of 15 alternating batches):")
    for mode in ("weights", "ack"):
        d, p = ab[f"direct_{mode}"], ab[f"step_{mode}"]
        print(f"  {MODES[mode]:24s} direct fused-kernel call {d:7.1f} us, public "
              f"optimizer.step() {p:7.1f} us; the direct call saves {p - d:6.1f} us = "
              f"{100 * (p - d) / d:5.1f}% of the server's work per push")
    if args.adam_only:
        print(f"load average at end {os.getloadavg()[0]:.2f}")
        return
    cl = client_costs_us(weights)
    print(f"pusher work per push, in-process, no transport: pack named gradients "
          f"{cl['pack']:.1f} us (what a worker with FlatGradients, and the pushers below, "
          f"skip); decode a weights reply into writable arrays "
          f"{cl['decode_copy']:.1f} us (weights back only)")
    tr = args.transport
    echo_w = bare_transport_s(n, args.rounds, back=True, transport=tr)
    echo_a = bare_transport_s(n, args.rounds, back=False, transport=tr)
    where = "loopback TCP" if tr == "tcp" else "ipc:// (Unix domain sockets)"
    print(f"transport: {where}")
    print(f"bare ZeroMQ echo: {mb:.2f} MB up + {mb:.2f} MB down p50 "
          f"{echo_w[0] * 1e3:.3f} ms, min {echo_w[1] * 1e3:.3f} ms; {mb:.2f} MB up + 2 bytes "
          f"down p50 {echo_a[0] * 1e3:.3f} ms, min {echo_a[1] * 1e3:.3f} ms")
    lat = latency(weights, args.rounds, tr)
    floor_w = echo_w[0] * 1e3 + st["handle_weights"] / 1e3
    floor_a = echo_a[0] * 1e3 + st["handle_ack"] / 1e3
    names = {"push_weights": "push with weights back", "push_ack": "push only",
             "push_pull": "push only + PULL of the new weights", "pull": "full weights PULL"}
    print("latency, 1 client (p50 / p90 / min):")
    for key, label in names.items():
        x = lat[key]
        ratio = ""
        if key == "push_weights":
            ratio = f"; p50 / (echo up+down p50 + server work) = {x['p50'] / floor_w:.2f}"
        elif key == "push_ack":
            ratio = f"; p50 / (echo up p50 + server work) = {x['p50'] / floor_a:.2f}"
        print(f"  {label:36s} {x['p50']:.3f} / {x['p90']:.3f} / {x['min']:.3f} ms{ratio}")
    counts = [int(x) for x in args.pushers.split(",") if x.strip()]

    def verdict(r: dict[str, float]) -> str:
        if tr != "tcp":
            return "(the 1000/s target is set for loopback TCP)"
        return f"target 1000/s {'met' if r['updates_per_s'] >= 1000 else 'NOT met'}"

    for mode in modes:
        print(f"throughput, {MODES[mode]}, {args.seconds:g} s each, {where}:")
        for k in counts:
            # The floor and the server back to back, so both see the same machine load.
            floor = throughput(weights, k, args.seconds, mode, bare=True, transport=tr)
            r = throughput(weights, k, args.seconds, mode, bare=False, transport=tr)
            lag = (f", mean policy lag {r['mean_lag']:.2f}" if mode == "weights" else "")
            print(f"  {k} pusher process(es): {r['updates_per_s']:.0f} updates/s "
                  f"({r['updates']} in {args.seconds:g} s{lag}); CPU per update: server "
                  f"{r['server_cpu_ms']:.3f} ms, pushers {r['pusher_cpu_ms']:.3f} ms; "
                  f"bare floor {floor['updates_per_s']:.0f} updates/s (server "
                  f"{floor['server_cpu_ms']:.3f} ms, pushers {floor['pusher_cpu_ms']:.3f} ms "
                  f"CPU per update); ratio to the floor "
                  f"{r['updates_per_s'] / max(floor['updates_per_s'], 1e-9):.2f}; {verdict(r)}")
    print(f"load average at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
