"""Golden replays: a regression pin for the rules.

Each ``tests/data/golden_*.json`` is a recorded game; replaying its actions must reproduce
every per-step state digest. A failure names the first step whose state differs. If the rules
were changed on purpose, regenerate with ``python tests/data/make_golden.py`` and commit the
new files with the rule change."""
from __future__ import annotations

import importlib.util
from collections import Counter
from pathlib import Path

import pytest

from env.replays.replay import check, game_events, load

DATA = Path(__file__).resolve().parent / "data"
GOLDENS = sorted(DATA.glob("golden_*.json"))
REGENERATE = ("if the rules changed on purpose, regenerate with "
              "`python tests/data/make_golden.py`")


def _generator():
    spec = importlib.util.spec_from_file_location("make_golden", DATA / "make_golden.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_goldens_exist_and_are_small():
    names = {p.name for p in GOLDENS}
    expected = {f"golden_{name}.json" for name in _generator().GOLDENS}
    assert names == expected
    total = sum(p.stat().st_size for p in GOLDENS)
    assert total < 200_000, f"goldens take {total} bytes"


@pytest.mark.parametrize("path", GOLDENS, ids=[p.stem for p in GOLDENS])
def test_golden_replays_match_every_digest(path):
    rep = load(path)
    result = check(rep)
    assert result.ok, f"{path.name}: {result.error} ({REGENERATE})"
    assert result.matched == len(rep.actions) > 0
    assert rep.result["done"], "a golden is a finished game"


V1_GOLDENS = sorted((DATA / "v1").glob("golden_*.json"))


@pytest.mark.parametrize("path", V1_GOLDENS, ids=[p.stem for p in V1_GOLDENS])
def test_version_1_replays_still_replay_and_verify(path):
    """Files written before flames had owners (replay format 1) still check, digest by
    digest, against today's rules; their version 2 twins record the same game."""
    old = load(path)
    assert old.version == 1
    result = check(old)
    assert result.ok, f"{path.name}: {result.error}"
    assert result.matched == len(old.actions) > 0
    new = load(DATA / path.name)
    assert new.version == 2
    deaths = new.result["deaths"]
    without_burned = {**new.result, "deaths": {
        a: {k: v for k, v in d.items() if k != "burned_by"} for a, d in deaths.items()}}
    assert (new.actions, without_burned, new.initial_state) == (old.actions, old.result,
                                                                old.initial_state)
    assert new.digests != old.digests  # version 2 digests cover the flames' owners


@pytest.fixture(scope="module")
def coverage():
    configs, results, events, suicides, timeouts = set(), Counter(), Counter(), 0, 0
    for path in GOLDENS:
        rep = load(path)
        configs.add(rep.config)
        results[rep.result["result"]] += 1
        results[rep.config, rep.result["result"]] += 1
        states = check(rep).states
        events.update(game_events(states))
        suicides += sum(int(a) in d["by"] for a, d in rep.result["deaths"].items())
        timeouts += states[-1].step_count >= states[-1].config.max_steps
    return configs, results, events, suicides, timeouts


def test_goldens_cover_configs_results_and_rules(coverage):
    configs, results, events, suicides, timeouts = coverage
    assert configs == {"mini", "OneVsOne-v0", "ffa", "team"}
    assert results["Win"] and results["Tie"]
    assert results["ffa", "Win"] and results["team", "Win"] and results["mini", "Win"]
    assert timeouts >= 1 and suicides >= 1
    for key in ("bombs_laid", "chain_explosions", "kicks", "wood_destroyed",
                "pickups_extra_bomb", "pickups_incr_range", "pickups_kick", "deaths"):
        assert events[key] > 0, f"no golden covers {key}"


@pytest.mark.slow
def test_the_generator_reproduces_the_goldens():
    # Also depends on the agents' play (rule-based included), hence not a default test.
    for name, rep in _generator().build_all().items():
        assert rep.to_json() == (DATA / f"golden_{name}.json").read_text(), name
