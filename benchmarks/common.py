"""Timing helpers shared by the benchmark scripts in this folder.

Figures on a shared, noisy machine are only meaningful as the best of several repetitions
(the least-disturbed run) and next to a baseline timed in the same run, so every helper
here returns raw seconds and leaves the comparison to the caller. The clock is a choice:
``CPU_CLOCK`` (this process's CPU time) leaves out the time other processes hold the core,
which on a loaded machine is most of the noise; ``WALL_CLOCK`` is what a user waits.

Scripts import it as ``from common import ...`` after putting this folder on ``sys.path``
(``benchmarks/`` is not a package), or as ``benchmarks.common`` from the repository root.
"""
from __future__ import annotations

import os
import platform
import sys
import time
from typing import Any, Callable

try:  # an entry point like the CLI: oneDNN's cache size, numba's cache checked (once)
    from workers.launch.processes import prepare_process
except ImportError:  # run from outside the repository root without the package installed
    pass
else:
    prepare_process()

CPU_CLOCK: Callable[[], float] = time.process_time
WALL_CLOCK: Callable[[], float] = time.perf_counter


def pin_to_one_core(core: int = 0) -> bool:
    """Pin this process to one CPU core, as the reference figures were taken; returns
    whether pinning was possible (it is not on macOS or Windows)."""
    if not hasattr(os, "sched_setaffinity"):
        return False
    try:
        os.sched_setaffinity(0, {core})
    except OSError:
        return False
    return True


def best_of(fn: Callable[[], Any], repeat: int = 5,
            clock: Callable[[], float] = WALL_CLOCK) -> float:
    """Seconds (by ``clock``) of the fastest of ``repeat`` calls of ``fn``."""
    if repeat < 1:
        raise ValueError(f"repeat must be at least 1, got {repeat}")
    best = float("inf")
    for _ in range(repeat):
        t0 = clock()
        fn()
        best = min(best, clock() - t0)
    return best


def chunked_best(chunk: Callable[[int], Any], chunks: int, repeat: int = 5,
                 clock: Callable[[], float] = WALL_CLOCK) -> float:
    """Seconds for all of ``chunk(0) .. chunk(chunks - 1)``, each chunk timed ``repeat``
    times and counted at its fastest. The same work timed in many short pieces: on a loaded
    machine most pieces run undisturbed at least once, where a long run rarely does."""
    if chunks < 1 or repeat < 1:
        raise ValueError(f"chunks and repeat must be at least 1, got {chunks} and {repeat}")
    best = [float("inf")] * chunks
    for _ in range(repeat):
        for i in range(chunks):
            t0 = clock()
            chunk(i)
            best[i] = min(best[i], clock() - t0)
    return sum(best)


def per_call_us(fn: Callable[[], Any], calls: int, repeat: int = 5,
                clock: Callable[[], float] = WALL_CLOCK) -> float:
    """Microseconds per call of ``fn`` (best of ``repeat`` batches of ``calls`` calls),
    less the cost of the empty timing loop itself."""
    if calls < 1:
        raise ValueError(f"calls must be at least 1, got {calls}")
    rng = range(calls)

    def batch() -> None:
        for _ in rng:
            fn()

    def empty() -> None:
        for _ in rng:
            pass

    loop = best_of(empty, repeat, clock)
    return max(best_of(batch, repeat, clock) - loop, 0.0) / calls * 1e6


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (or ``platform.processor()``)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine_description() -> str:
    """One line naming the CPU, the cores this process may use, Python and numpy."""
    try:
        import numpy
        np_version = numpy.__version__
    except ImportError:
        np_version = "absent"
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = ""
    if hasattr(os, "getloadavg"):
        load = ", load avg %.2f" % os.getloadavg()[0]
    return (f"{cpu_model()}, {os.cpu_count()} cores ({usable} usable by this process){load}, "
            f"Python {platform.python_version()} ({sys.implementation.name}), numpy {np_version}")
