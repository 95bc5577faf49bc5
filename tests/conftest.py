"""Hypothesis profiles: random exploration locally, a fixed derandomized run in CI; and
Ctrl-C delivered to the processes the tests start.

Local runs (no environment variable) keep Hypothesis's default: fresh random examples every
run, and its example database replaying past failures. CI sets
``PI_A3C_HYPOTHESIS_PROFILE=ci`` (`.ci/run`): every property test then draws the same
examples on every run (derandomized, no database), so a clean checkout passes or fails the
same way each time; a failure found by local exploration is fixed and pinned as an explicit
test, not left to chance.

A suite started in the background by a non-interactive shell (``pytest ... &``, nohup)
inherits SIGINT ignored, and so would every ``pi-a3c train`` a test starts: the tests that
stop a run with Ctrl-C would then wait out its whole duration and fail. The suite restores
the default, so its children get it too.

The suite is an entry point like the CLI: it prepares the process once (oneDNN's cache size,
numba's disk cache checked against the sources; `workers.launch.processes.prepare_process`)."""
from __future__ import annotations

import os
import signal

from hypothesis import settings

from workers.launch.processes import prepare_process

prepare_process()

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev")
settings.load_profile(os.environ.get("PI_A3C_HYPOTHESIS_PROFILE", "dev"))

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
