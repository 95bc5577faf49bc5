"""Hypothesis profiles: random exploration locally, a fixed derandomized run in CI.

Local runs (no environment variable) keep Hypothesis's default: fresh random examples every
run, and its example database replaying past failures. CI sets
``PI_A3C_HYPOTHESIS_PROFILE=ci`` (`.ci/run`): every property test then draws the same
examples on every run (derandomized, no database), so a clean checkout passes or fails the
same way each time; a failure found by local exploration is fixed and pinned as an explicit
test, not left to chance."""
from __future__ import annotations

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev")
settings.load_profile(os.environ.get("PI_A3C_HYPOTHESIS_PROFILE", "dev"))
