"""Where every random stream of a training run comes from.

One `numpy.random.SeedSequence` per worker process, keyed by the run seed and the worker's
identity, and from it one child per component (acting, each game slot's boards, each
opponent, the planner), each named by its place in ``spawn_key``. SeedSequence hashes the
whole key, so streams that differ in any key entry are independent (no ``seed + i * 1009``
arithmetic that two processes can land on alike).

Worker identity:

* ``pi-a3c train`` keys its workers by their slot name (``a3c-0``, ``demo-1``) and restart
  count: a run is reproducible from its seed.
* ``pi-a3c worker`` keys them by their worker id, whose default prefix holds the host name
  and the process id (``a3c-HOST-PID-0``), so workers started on two hosts, twice on one
  host, or next to a local ``train`` never replay each other's streams. An explicit ``--id``
  makes a worker's streams reproducible; two hosts given the same ``--id`` would share them
  (as they would share one name at the server).
"""
from __future__ import annotations

import hashlib

import numpy as np

TRAIN_ORIGIN = 0
"""First key entry of a worker started by ``pi-a3c train``."""
WORKER_ORIGIN = 1
"""First key entry of a worker started by ``pi-a3c worker``."""

# Component keys, one per consumer of randomness inside a worker.
ACTING = 0
"""Action sampling of an A3C worker; the in-process planner of a demonstrator."""
GAMES = 1
"""Game slot g of the worker: ``(GAMES, g)``; below it `BOARDS`, `OPPONENT`, `EXPERT`
and `LAPSES`."""
PLANNER = 2
"""The seed a demonstrator hands its planner client (each request's seed is drawn from it)."""
REPLAY = 3
"""A demonstrator's draws of replayed frames (`workers.replay`)."""
LEARNER_PLAYS = 4
"""A demonstrator's draws of who plays each move and the learner's sampled actions
(`TrainConfig.demonstrator_plays` below 1)."""
BOARDS = 0
"""Under a game slot: new boards and the learner's seat."""
OPPONENT = 1
"""Under a game slot: ``(OPPONENT, i)`` is the opponent in seat i."""
EXPERT = 2
"""Under a game slot: the agent a demonstrator imitates in the planner's place
(`TrainConfig.demonstrator_agent`)."""
LAPSES = 3
"""Under a game slot: which of the opponents' moves lapse to Stop (`TrainConfig.opponent_lapse`)."""


def name_key(name: str) -> int:
    """A stable 64-bit number for ``name`` (Python's ``hash`` changes per process)."""
    return int.from_bytes(hashlib.blake2b(name.encode(), digest_size=8).digest(), "little")


def worker_sequence(run_seed: int, origin: int, worker_id: str, restarts: int = 0
                    ) -> np.random.SeedSequence:
    """The root of one worker process's streams."""
    if isinstance(run_seed, bool) or not isinstance(run_seed, int) or run_seed < 0:
        raise ValueError(f"the run seed must be a non-negative integer, got {run_seed!r}")
    return np.random.SeedSequence(run_seed, spawn_key=(origin, name_key(worker_id),
                                                       int(restarts)))


def as_sequence(seed: int | np.random.SeedSequence) -> np.random.SeedSequence:
    """``seed`` itself when it is a SeedSequence, else the SeedSequence of that integer
    (what tests and single objects built by hand use)."""
    if isinstance(seed, np.random.SeedSequence):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"a seed must be a non-negative integer, got {seed!r}")
    return np.random.SeedSequence(int(seed))


def child(seq: np.random.SeedSequence, *key: int) -> np.random.SeedSequence:
    """The component of ``seq`` named ``key`` (the same key always gives the same stream)."""
    return np.random.SeedSequence(seq.entropy, spawn_key=tuple(seq.spawn_key) + key,
                                  pool_size=seq.pool_size)


def generator(seq: np.random.SeedSequence, *key: int) -> np.random.Generator:
    return np.random.default_rng(child(seq, *key))


def int_seed(seq: np.random.SeedSequence, *key: int) -> int:
    """A 63-bit integer seed from the component ``key``, for APIs that take an int."""
    return int(child(seq, *key).generate_state(1, np.uint64)[0] >> np.uint64(1))


__all__ = ["ACTING", "BOARDS", "EXPERT", "GAMES", "LAPSES", "LEARNER_PLAYS", "OPPONENT", "PLANNER",
           "REPLAY", "TRAIN_ORIGIN", "WORKER_ORIGIN", "as_sequence", "child", "generator",
           "int_seed", "name_key", "worker_sequence"]
