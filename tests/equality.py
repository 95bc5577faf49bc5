"""Exact equality of what an env returns (observations, rewards, infos), nested through
dicts, tuples and lists, with arrays compared by dtype and content and every other value by
type and value: the engine-equivalence tests of the Gymnasium and PettingZoo adapters."""
from __future__ import annotations

from typing import Any

import numpy as np


def same(a: Any, b: Any) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    return type(a) is type(b) and a == b
