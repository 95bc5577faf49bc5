"""The compiled twin of the game: the numba step on a packed state (`kernel`), the learner's
planes built from it (`kernel_obs`), the rule-based agent's decision on it (`rule_based`),
and the keeper of numba's disk cache (`jit_cache`).

Everything here is checked against the readable game one level up (`env.rules`,
`env.features`, and `env.agents.rule_based`, which sits above this package with the other
agents and is held to its twin by `tests/test_rule_based_twin.py`); nothing in the pure game imports this package, so ``import env`` never
loads numba. Entry points call `jit_cache.refresh_caches` once before the first compiled
call (see that module)."""
