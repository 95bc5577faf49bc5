"""Every rule case of `test_rules.py` again, stepped by the compiled kernel (`env.compiled.kernel`).

The kernel is a second implementation of the rules; running the same ASCII-art cases
through it (with exact boards, positions, lives, rewards and death attributions) is what
lets the planner trust it. Importing the tests here makes pytest collect them a second
time in this module, where the fixture below swaps the `step` they call.
"""
from __future__ import annotations

import pytest

import boards
import test_rules
from env.compiled.kernel import kernel_step
from test_rules import *  # noqa: F401,F403  (re-collects every rule test in this module)


@pytest.fixture(autouse=True)
def _step_with_the_kernel(monkeypatch):
    monkeypatch.setattr(test_rules, "step", kernel_step)
    monkeypatch.setattr(boards, "step", kernel_step)  # its multi-step helper


def test_the_kernel_is_what_these_tests_call():
    assert test_rules.step is kernel_step and boards.step is kernel_step
