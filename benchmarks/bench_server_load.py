"""Load on one parameter server: many pushers sending real-size gradients at full rate over
loopback TCP for a fixed window (issue 21, item 9).

    .venv/bin/python benchmarks/bench_server_load.py [--pushers 64,256] [--seconds 60]
                                                     [--processes 4] [--want-weights]

The real ``ParameterServer`` runs in its own process with the paper's network on the 8x8 board
(``bench_server.paper_weights``: about 300k float32 parameters, 1.2 MB a gradient). The
pushers are DEALER sockets, as many as asked, spread over ``--processes`` processes (a few
processes each driving many sockets: on a 2-core machine, 256 Python processes would
measure the scheduler, not the server). Each socket keeps exactly one PUSH in flight, as a
worker does: when its reply comes it sends the next one, based on the version that reply
named (as a worker that had just received those weights). Pushes ask for an acknowledgement
only (``want_weights=False``; ``--want-weights`` asks for the weights back, 1.2 MB a reply).

Reported, for the measured window:
- applied/s: updates the server applied in the window (its version before and after);
- ack latency p50/p99/max: from send to reply, at each socket;
- staleness: the server's own policy-lag histogram (``roles.a3c.lag_histogram``);
- server RSS every second (``/proc/PID/status``);
- server CPU per applied push (``/proc/PID/stat``, its ZeroMQ I/O thread included): the cost
  that sets one server's ceiling, 1 / (CPU per push) updates per second per core;
- exactly once: the updates the server counted, its version, and the accepted replies the
  pushers received must be the same number, and every push sent must have had its reply.

Baselines in the same run: a bare fused Adam step on the same vector (``bench_server``), so the
CPU per push is also given as a multiple of the optimizer's own step, and 1 pusher on the same
server (the latency a lone worker sees).
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_server import bare_adam_step_us, paper_weights  # noqa: E402
from common import machine_description  # noqa: E402

_CTX = mp.get_context("spawn")
DRAIN_TIMEOUT_S = 30.0
"""Bound on the wait for the replies still in flight when the window closes."""


def _serve(weights: dict[str, np.ndarray], q: Any, stop: Any) -> None:
    from parameter_server.server import ParameterServer

    server = ParameterServer(weights, "tcp://127.0.0.1:*", "tcp://127.0.0.1:*", None,
                             max_workers=4096)
    q.put((server.endpoint, server.stats_endpoint, server.epoch, os.getpid()))
    server.serve_forever(stop_event=stop)
    server.close()


def _push(endpoint: str, first: int, count: int, epoch: int, layout_items: list,
          want_weights: bool, start_at: float, seconds: float, q: Any) -> None:
    """``count`` DEALER sockets, one push in flight each, from ``start_at`` for ``seconds``."""
    import zmq

    from parameter_server import protocol as P

    layout = P.TensorLayout(layout_items)
    rng = np.random.default_rng(first)
    grads = P.Packed(layout, (rng.standard_normal(layout.size) * 1e-4).astype(np.float32))
    ctx = zmq.Context()
    poller = zmq.Poller()
    socks, ids = [], []
    for i in range(count):
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(endpoint)
        socks.append(s)
        ids.append(f"load-{first + i}")
        poller.register(s, zmq.POLLIN)
    index = {s: i for i, s in enumerate(socks)}
    seq = [0] * count
    base = [0] * count
    sent_at = [0.0] * count
    in_flight = [False] * count
    latencies: list[float] = []
    sent = replies = accepted = 0
    refused: dict[str, int] = {}
    while time.time() < start_at:
        time.sleep(0.001)
    end = time.monotonic() + seconds

    def send(i: int) -> None:
        nonlocal sent
        seq[i] += 1
        socks[i].send_multipart(P.encode_push(seq[i], "a3c", ids[i], base[i], grads,
                                              want_weights=want_weights, epoch=epoch),
                                copy=False)
        sent_at[i] = time.perf_counter()
        in_flight[i] = True
        sent += 1

    for i in range(count):
        send(i)
    drain_until = None
    while any(in_flight):
        now = time.monotonic()
        if now >= end and drain_until is None:
            drain_until = now + DRAIN_TIMEOUT_S
        if drain_until is not None and now > drain_until:
            break
        for sock, _ in poller.poll(100):
            i = index[sock]
            reply = P.decode_reply(sock.recv_multipart(copy=False))
            latencies.append(time.perf_counter() - sent_at[i])
            in_flight[i] = False
            replies += 1
            if reply.accepted:
                accepted += 1
            else:
                refused[reply.reason or "?"] = refused.get(reply.reason or "?", 0) + 1
            base[i] = reply.version
            if time.monotonic() < end:
                send(i)
    for s in socks:
        s.close(linger=0)
    ctx.term()
    q.put({"sent": sent, "replies": replies, "accepted": accepted, "refused": refused,
           "lost": sum(in_flight), "latencies": np.asarray(latencies, np.float32)})


def _proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all its threads), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _proc_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _stats(endpoint: str) -> dict[str, Any]:
    from parameter_server.client import read_stats

    return read_stats(endpoint, timeout_s=30.0)


def run_load(weights: dict[str, np.ndarray], pushers: int, seconds: float, processes: int,
             want_weights: bool) -> dict[str, Any]:
    """One fresh server, ``pushers`` sockets over ``processes`` processes; the figures."""
    from parameter_server import protocol as P

    q, stop = _CTX.Queue(), _CTX.Event()
    server = _CTX.Process(target=_serve, args=(weights, q, stop), daemon=True)
    server.start()
    endpoint, stats_endpoint, epoch, pid = q.get(timeout=120)
    layout = [[n, list(np.shape(w))] for n, w in weights.items()]
    results_q = _CTX.Queue()
    procs = []
    per = [pushers // processes + (1 if i < pushers % processes else 0)
           for i in range(min(processes, pushers))]
    start_at = time.time() + 5.0 + 0.05 * pushers  # spawn and connect before the window
    first = 0
    for count in per:
        p = _CTX.Process(target=_push, args=(endpoint, first, count, epoch, layout,
                                             want_weights, start_at, seconds, results_q),
                         daemon=True)
        p.start()
        procs.append(p)
        first += count
    while time.time() < start_at:
        time.sleep(0.01)
    before = _stats(stats_endpoint)
    cpu0, t0 = _proc_cpu_s(pid), time.monotonic()
    rss: list[float] = []
    while time.monotonic() - t0 < seconds:
        rss.append(_proc_rss_mb(pid))
        time.sleep(min(1.0, max(0.0, seconds - (time.monotonic() - t0))))
    cpu1, t1 = _proc_cpu_s(pid), time.monotonic()
    mid = _stats(stats_endpoint)
    results = [results_q.get(timeout=seconds + DRAIN_TIMEOUT_S + 60) for _ in procs]
    for p in procs:
        p.join(30)
    after = _stats(stats_endpoint)
    rss.append(_proc_rss_mb(pid))
    stop.set()
    server.join(30)
    if server.is_alive():
        server.kill()
    lat = np.concatenate([r["latencies"] for r in results]) * 1e3
    accepted = sum(r["accepted"] for r in results)
    refused: dict[str, int] = {}
    for r in results:
        for k, v in r["refused"].items():
            refused[k] = refused.get(k, 0) + v
    window_updates = mid["updates"] - before["updates"]
    return {
        "pushers": pushers, "processes": len(procs), "seconds": t1 - t0,
        "applied_per_s": window_updates / (t1 - t0),
        "server_cpu_s": cpu1 - cpu0,
        "cpu_per_push_us": 1e6 * (cpu1 - cpu0) / max(1, window_updates),
        "latency_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                       "max": float(lat.max()), "samples": int(lat.size)},
        "lag_histogram": after["roles"].get("a3c", {}).get("lag_histogram", {}),
        "mean_lag": after["roles"].get("a3c", {}).get("mean_lag"),
        "max_lag": after["roles"].get("a3c", {}).get("max_lag"),
        "rss_mb": rss,
        "sent": sum(r["sent"] for r in results),
        "replies": sum(r["replies"] for r in results),
        "lost": sum(r["lost"] for r in results),
        "accepted": accepted, "refused_by_pushers": refused,
        "server_updates": after["updates"], "server_version": after["version"],
        "server_refused": after["refused"],
        "exactly_once": (after["updates"] == after["version"] == accepted
                         and sum(r["sent"] for r in results) == sum(r["replies"] for r in results)),
        "num_params": sum(int(np.size(w)) for w in weights.values()),
        "header_bytes": P.MAX_HEADER_BYTES,
    }


def _print(r: dict[str, Any]) -> None:
    lat = r["latency_ms"]
    rss = r["rss_mb"]
    print(f"\n{r['pushers']} pushers ({r['processes']} processes), {r['seconds']:.1f} s window:")
    print(f"  applied/s            {r['applied_per_s']:.1f}")
    print(f"  ack latency          p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms, max "
          f"{lat['max']:.1f} ms ({lat['samples']} replies)")
    print(f"  server CPU per push  {r['cpu_per_push_us']:.0f} us ({r['server_cpu_s']:.1f} s CPU "
          f"in the window: {r['server_cpu_s'] / r['seconds']:.2f} cores)")
    print(f"  staleness            mean {r['mean_lag']:.1f}, max {r['max_lag']}; histogram "
          + ", ".join(f"{k}: {v}" for k, v in r["lag_histogram"].items()))
    print(f"  server RSS           start {rss[0]:.0f} MB, max {max(rss):.0f} MB, end "
          f"{rss[-1]:.0f} MB; every 1 s: " + " ".join(f"{x:.0f}" for x in rss))
    print(f"  exactly once         {'yes' if r['exactly_once'] else 'NO'}: sent {r['sent']}, "
          f"replies {r['replies']} (lost {r['lost']}), accepted {r['accepted']}, server "
          f"updates {r['server_updates']}, version {r['server_version']}, refused "
          f"{r['server_refused'] or 0} (pushers saw {r['refused_by_pushers'] or 0})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pushers", default="64,256")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--processes", type=int, default=4)
    ap.add_argument("--want-weights", action="store_true")
    args = ap.parse_args()
    weights, source = paper_weights()
    n = sum(int(np.size(w)) for w in weights.values())
    print(f"machine: {machine_description()}")
    print(f"weights: {source}, {n} float32 parameters ({4 * n / 1e6:.2f} MB a gradient); "
          f"replies: {'the weights' if args.want_weights else 'acknowledgements only'}")
    adam = bare_adam_step_us(n)
    kernel = adam["kernel"] if adam["fused"] else adam["step"]
    print(f"baseline: bare fused Adam step on the same vector {kernel:.0f} us "
          f"(optimizer.step() {adam['step']:.0f} us)")
    lone = run_load(weights, 1, min(10.0, args.seconds), 1, args.want_weights)
    _print(lone)
    for count in [int(x) for x in args.pushers.split(",")]:
        r = run_load(weights, count, args.seconds, args.processes, args.want_weights)
        _print(r)
        print(f"  vs baselines         CPU per push {r['cpu_per_push_us'] / kernel:.1f}x the bare "
              f"Adam step; p50 latency {r['latency_ms']['p50'] / lone['latency_ms']['p50']:.1f}x "
              f"a lone pusher's; applied/s {r['applied_per_s'] / lone['applied_per_s']:.2f}x a "
              f"lone pusher's; ceiling at this cost 1e6/{r['cpu_per_push_us']:.0f} = "
              f"{1e6 / r['cpu_per_push_us']:.0f} updates/s per server core")


if __name__ == "__main__":
    main()
