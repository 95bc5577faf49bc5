"""What every process of a run shares: how children are started, where their output goes,
how a child notices its supervisor is gone, and the once-per-process preparation of an entry
point (the CLI, a test session, a benchmark script).

One copy of each, used by the local supervisor, the evaluator, the experiment runner and
the worker processes' entry point (`worker_main`)."""
from __future__ import annotations

import functools
import multiprocessing as mp
import os
import signal
import sys
from typing import Any

import numpy as np

FORKSERVER_PRELOAD = ("torch", "numpy", "zmq", "env", "env.features", "env.compiled.kernel",
                      "planner_service.mcts", "parameter_server.server", "workers.worker",
                      "workers.launch.eval_loop", "workers.launch.supervisor")
"""Imported once by the fork server, so every child starts with them loaded."""

COMPILED_ABOVE_THE_GAME = ("planner_service.progress", "planner_service.jit_search",
                           "planner_service.jit_policy")
"""Compiled modules outside `env.compiled` whose numba cache `prepare_process` keeps honest."""


@functools.lru_cache(maxsize=None)
def spawn_context() -> Any:
    """The multiprocessing context every child of a run is started from: a fork server
    (children fork from a clean process that has imported torch and the game once; the
    supervisor itself never imports torch). Made on first use, not at import."""
    context = mp.get_context("forkserver")
    context.set_forkserver_preload(list(FORKSERVER_PRELOAD))
    return context


@functools.lru_cache(maxsize=None)
def prepare_process() -> None:
    """Once per process, at an entry point, before any network or compiled call:

    - oneDNN (torch's CPU convolutions) keeps its compiled kernels ("primitives") in a cache
      of 1024 by default, one per layer, pass and batch size. A worker's update batch takes
      dozens of sizes (the frames of its segments vary), and with the acting batches that is
      a few thousand primitives: at the default the cache thrashes and kernels are compiled
      again, which cost the bf16 loop up to a fifth of its speed in
      `benchmarks/bench_workers.py` (docs/benchmarks.md). It must be set before any
      primitive exists; a user's own setting wins, and children inherit it.
    - numba's disk cache of every compiled module is dropped where a file it depends on
      changed (`env.compiled.jit_cache.refresh_caches`)."""
    os.environ.setdefault("ONEDNN_PRIMITIVE_CACHE_CAPACITY", "8192")
    from env.compiled.jit_cache import refresh_caches

    refresh_caches(COMPILED_ABOVE_THE_GAME)


def redirect_output(path: str) -> None:
    """Send this process's stdout and stderr (the file descriptors too, for C libraries'
    output) to the end of the log at ``path``, line-buffered."""
    fh = open(path, "a", buffering=1)
    os.dup2(fh.fileno(), 1)
    os.dup2(fh.fileno(), 2)
    sys.stdout = sys.stderr = fh


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` exists. Children of a forkserver cannot use their parent pid
    for this (their parent is the fork server, which outlives the supervisor while they run),
    so the supervisor's own pid is passed down and probed with signal 0."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def worker_main(config: Any, role: str, worker_id: str, server: str,
                seed: int | np.random.SeedSequence,
                log_path: str | None = None, supervisor_pid: int | None = None) -> None:
    """Entry point of a worker OS process (``pi-a3c worker`` and the `train` supervisor).

    One torch thread: the workers are the parallelism, and threads fighting over the same
    cores make every worker slower. SIGTERM and SIGINT finish the current update and exit;
    with ``supervisor_pid`` the worker also exits when that process is gone, so a killed
    supervisor leaves no orphans reconnecting forever."""
    import torch

    from ..actors import teaching_report
    from ..model import WeightsMismatch
    from ..worker import Worker

    prepare_process()
    torch.set_num_threads(1)
    if log_path is not None:
        redirect_output(log_path)
    stop = {"now": False}

    def _stop(signum: int, frame: Any) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    with Worker(config, role, worker_id, server, seed) as worker:
        worker.log(f"{worker_id}: {role} worker (pid {os.getpid()}, {worker.arithmetic}) -> "
                   f"{server}")
        try:
            s = worker.run(lambda: stop["now"] or (supervisor_pid is not None
                                                   and not process_alive(supervisor_pid)))
        except WeightsMismatch as exc:
            worker.log(f"{worker_id}: the server's weights do not fit this network ({exc}); "
                       f"check --game and --terminal-prediction")
            raise SystemExit(2) from None
    replayed = f"{s.replayed} of them replayed, " if s.replayed else ""
    worker.log(f"{worker_id}: stopped after {s.updates} updates ({replayed}{s.refused} refused), "
               f"{s.frames} frames, {s.episodes} episodes, version {s.version}"
               f"{teaching_report(worker.act)}")


__all__ = ["FORKSERVER_PRELOAD", "prepare_process", "process_alive", "redirect_output",
           "spawn_context", "worker_main"]
