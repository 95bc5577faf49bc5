"""Linear schedules on a run's clocks (versions, training time, env frames): the server's
learning-rate decay and the workers' opponent lapse fall the same way."""
from __future__ import annotations

from typing import Iterable


def left_of(horizons: Iterable[tuple[float, float | None]]) -> float:
    """The share still left, 1 falling linearly to 0, of a schedule over ``(now, length)``
    clocks: the clock furthest along (``now / length``) sets it; a length of None does not
    count, and with none counting nothing has fallen (1). Pure."""
    progress = 0.0
    for now, length in horizons:
        if length is not None:
            progress = max(progress, max(now, 0) / length)
    return max(0.0, 1.0 - progress)
