"""The paper's comparisons in experiments/: each spec loads, is fair (the same processes in
every variant), and says what the paper compared."""
from __future__ import annotations

from pathlib import Path

import pytest

from experiments.runner import load_spec

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
SPECS = sorted(EXPERIMENTS.glob("comparison-*.toml"))  # the paper's; others go beyond it


def test_the_four_comparisons_are_there():
    assert [p.stem for p in SPECS] == ["comparison-1-static", "comparison-2-rule-based",
                                       "comparison-3-demonstrators", "comparison-4-nn-rollouts"]


@pytest.mark.parametrize("path", SPECS, ids=[p.stem for p in SPECS])
def test_a_spec_loads_fair_with_three_seeds_and_scales(path):
    exp = load_spec(path)
    assert exp.seeds == (1, 2, 3) and len(exp.variants) >= 2
    counts = {c.workers + c.demonstrators for c in exp.variants.values()}
    assert counts == {exp.processes}
    assert all(c.duration_s and c.eval_every_s > 0 for c in exp.variants.values())
    assert all(c.envs_per_worker == 1 for c in exp.variants.values())  # as the paper's workers
    assert "envs_per_worker = 1" in path.read_text()
    # The paper's scale is one override away, and stays fair.
    big = load_spec(path, processes=24, duration="12h")
    assert {c.workers + c.demonstrators for c in big.variants.values()} == {24}
    assert all(c.duration_s == 12 * 3600 for c in big.variants.values())


def test_what_each_spec_compares():
    by_name = {p.stem: load_spec(p) for p in SPECS}
    c1 = by_name["comparison-1-static"].variants
    assert [(c.demonstrators, c.rollouts) for c in c1.values()] == [(0, 75), (1, 75), (1, 150)]
    assert {c.opponent for c in c1.values()} == {"static"}
    c2 = by_name["comparison-2-rule-based"].variants
    assert [(c.demonstrators, c.rollouts) for c in c2.values()] == [(0, 75), (1, 75), (1, 150)]
    assert {c.opponent for c in c2.values()} == {"rule-based"}
    c3 = by_name["comparison-3-demonstrators"].variants
    assert [(c.demonstrators, c.rollouts) for c in c3.values()] == [(1, 150), (3, 150),
                                                                    (6, 150)]
    c4 = by_name["comparison-4-nn-rollouts"].variants
    assert [c.rollout_policy for c in c4.values()] == ["policy", "random"]
    assert {(c.demonstrators, c.opponent) for c in c4.values()} == {(1, "rule-based")}


def test_the_action_filter_spec_is_fair_and_differs_only_by_the_filter():
    exp = load_spec(EXPERIMENTS / "static-action-filter.toml")
    v = exp.variants
    assert {c.workers + c.demonstrators for c in v.values()} == {exp.processes}
    assert [(c.demonstrators, c.action_filter) for c in v.values()] == [
        (0, False), (1, False), (0, True), (1, True)]
    assert {c.opponent for c in v.values()} == {"static"}
    assert {c.envs_per_worker for c in v.values()} == {8}
    assert all(c.max_frames == 1_000_000 for c in v.values())


@pytest.mark.parametrize("path", sorted(EXPERIMENTS.glob("*.toml")),
                         ids=lambda p: p.stem)
def test_every_spec_loads_and_gives_each_variant_the_same_processes(path):
    exp = load_spec(path)
    assert exp.variants and {c.workers + c.demonstrators
                             for c in exp.variants.values()} == {exp.processes}
