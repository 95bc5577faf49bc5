"""Demonstration replay (named variant, not in the paper): a demonstrator keeps the frames
it imitated and pushes extra, pure imitation updates drawn from them.

Why: a search demonstrator is slow. On 2 cores against Static, a 75-simulation search
demonstrator made 11-12% of a run's frames, where the rule-based demonstrator made 57%, and
each of its updates is one Adam step at the server like any A3C worker's, so its share of
the steps is as small as its share of the frames. The learners that imitated most learned
most (docs/results.md, the frame shares of the search demonstrators). Replaying what the search already decided costs a
forward and a backward on the small network, against a search per frame: a demonstrator
with ``imitation_replay = K`` pushes K replayed updates after each of its own, so its share
of the updates rises about K+1-fold for little more time.

A replayed update is the imitation term alone (``imitation_coef`` x the cross-entropy to
the stored targets): the A3C terms need returns under the current policy, which old frames
do not have. It reports no frames, so the frame budget counts only frames played. Behind the
action filter each frame keeps the mask of the actions allowed there, and the replayed
policy is restricted to it as the live update's is.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from env.constants import NUM_ACTIONS

from .rollout import Segment


def imitation_targets(segment: Segment) -> np.ndarray:
    """[T, 6] float32: what a demonstrator's segment was imitated towards: its soft or gated
    targets where it has them (a gated-out move is an all-zero row), else the one-hot of
    the actions it took (the paper's target)."""
    if segment.targets is not None:
        return np.asarray(segment.targets, dtype=np.float32)
    one_hot = np.zeros((len(segment), NUM_ACTIONS), dtype=np.float32)
    one_hot[np.arange(len(segment)), segment.actions] = 1.0
    return one_hot


class DemonstrationReplay:
    """The last ``capacity`` imitated frames of one demonstrator (planes, targets and the
    action filter's masks), in a ring; `sample` draws a batch uniformly without
    replacement."""

    def __init__(self, capacity: int, planes: tuple[int, ...], rng: np.random.Generator) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.rng = rng
        channels, *board = planes
        # Stored channels-last, as the workers' networks take their planes (`ActorCritic.
        # use_channels_last`), so that a sample goes in without a transposing copy;
        # ``features`` is the [capacity, planes, n, n] view of it.
        self._store = np.zeros((capacity, *board, channels), dtype=np.float32)
        self.features = self._store.transpose(0, 3, 1, 2)
        self.targets = np.zeros((capacity, NUM_ACTIONS), dtype=np.float32)
        self.allowed = np.ones((capacity, NUM_ACTIONS), dtype=bool)
        """The actions the action filter allowed at each frame (all, without the filter)."""
        self.size = 0
        self._next = 0
        self.added = 0
        """Frames added since the start (those overwritten included)."""

    def add(self, segments: Sequence[Segment]) -> None:
        """Keep every frame of ``segments`` that was imitated (a row of its targets that is
        not all zero; a row an imitation gate's floor scaled down is kept at its weight);
        the oldest go first when the ring is full."""
        for seg in segments:
            targets = imitation_targets(seg)
            keep = targets.sum(axis=1) > 0
            allowed = (np.ones((len(seg), NUM_ACTIONS), dtype=bool) if seg.allowed is None
                       else np.asarray(seg.allowed, dtype=bool))
            features, targets = np.asarray(seg.features)[keep], targets[keep]
            allowed = allowed[keep]
            # More frames than the ring holds: only the last `capacity` would survive, so
            # only they are written (a full ring's order is the same from any start).
            skipped = max(0, len(targets) - self.capacity)
            self.added += skipped
            self._write(features[skipped:], targets[skipped:], allowed[skipped:])

    def _write(self, features: np.ndarray, targets: np.ndarray, allowed: np.ndarray) -> None:
        n = len(targets)
        assert n <= self.capacity, "add() writes at most a ring's worth at once"
        first = min(n, self.capacity - self._next)
        for store, rows in ((self.features, features), (self.targets, targets),
                            (self.allowed, allowed)):
            store[self._next:self._next + first] = rows[:first]
            store[:n - first] = rows[first:]
        self._next = (self._next + n) % self.capacity
        self.size = min(self.capacity, self.size + n)
        self.added += n

    def sample(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``n`` stored frames (all of them when fewer are stored), drawn uniformly without
        replacement: planes [n, planes, n, n] (a channels-last copy), targets [n, 6] and the
        filter's masks [n, 6] bool."""
        if self.size == 0:
            raise ValueError("the replay is empty")
        rows = self.rng.choice(self.size, size=min(n, self.size), replace=False)
        return self._store[rows].transpose(0, 3, 1, 2), self.targets[rows], self.allowed[rows]


__all__ = ["DemonstrationReplay", "imitation_targets"]
