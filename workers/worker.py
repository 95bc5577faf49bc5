"""One worker process: play, compute a gradient on the local network, push it, load the
weights that come back, and start over; reconnect with backoff when the server goes away.

Roles (paper, section 4.1): ``a3c`` acts by sampling the actor head; ``demonstrator`` acts
with the shallow MCTS planner and adds the planner-imitation loss, its A3C loss computed on the
planner's actions (with ``demonstrator_plays`` below 1 the learner's policy plays some of
its moves and the planner's choices are still imitated on all of them). Both report
finished episodes with their pushes.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch

from env import get_config
from env.features import plane_count

from parameter_server.protocol import TRAINING_ROLES, PushReply, WeightsReply

from .config import TrainConfig, opponent_lapse_at
from .actors import ExpertActor, LearnerPlays, PlannerActor
from .model import FlatGradients, build_model, network_health, set_weights
from .rollout import BatchActor, BatchCollector, KernelMatch, Segment, network_actor
from .seeding import ACTING, GAMES, LEARNER_PLAYS, REPLAY, as_sequence, child, generator
from .replay import DemonstrationReplay
from .update import UpdateStats, compute_batch_gradients, compute_replay_gradients


LOSS_LOG_S = 30.0
"""Seconds between a worker's log lines of mean loss terms."""


def _mean_terms(stats: list[UpdateStats]) -> str:
    """``name value`` for every field of ``stats``' mean (``-`` when there is none)."""
    if not stats:
        return " ".join(f"{name} -" for name in UpdateStats._fields)
    means = np.mean(np.array(stats, dtype=np.float64), axis=0)
    return " ".join(f"{name} {value:.4f}" for name, value in zip(UpdateStats._fields, means))


@dataclass
class WorkerSummary:
    """What one `Worker.run` did (for tests, logs and the exit line)."""

    updates: int = 0
    refused: int = 0
    frames: int = 0
    episodes: int = 0
    reconnects: int = 0
    version: int = -1
    replayed: int = 0
    """Of ``updates``, the replayed demonstration updates (`TrainConfig.imitation_replay`)."""


class Worker:
    """A worker of one role, talking to the server at ``server`` (a ``tcp://`` endpoint).

    It plays ``config.envs_per_worker`` games in lockstep (`BatchCollector`): one acting
    forward (or one round of plans) per step for all of them, one segment per game, and one
    update over all the segments. ``seed`` is the root of the worker's streams
    (`workers.seeding`; an int is taken as ``SeedSequence(seed)``): acting, each game slot
    and the planner draw from distinct children of it."""

    def __init__(self, config: TrainConfig, role: str, worker_id: str, server: str,
                 seed: int | np.random.SeedSequence,
                 log: Callable[[str], None] | None = None) -> None:
        if role not in TRAINING_ROLES:
            raise ValueError(f"role must be one of {TRAINING_ROLES}, got {role!r}")
        self.config = config
        self.role = role
        self.worker_id = worker_id
        self.server = server
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.seeds = as_sequence(seed)
        self.rng = generator(self.seeds, ACTING)
        board_size = get_config(config.game).board_size
        planes = plane_count(config.recent_cells)
        self.model = build_model(board_size, config.terminal_prediction, planes=planes,
                                 activation=config.activation).use_channels_last().use_precision(
            config.precision, config.envs_per_worker)
        self.arithmetic = (f"{config.envs_per_worker} game(s), "
                           f"{'bf16' if self.model.bf16 else 'fp32'}")
        """What the worker computes with, for its first log line (``auto`` resolved)."""
        # Gradients land in one flat vector that is pushed as it is (no per-push packing).
        self.flat_grads = FlatGradients(self.model)
        self.matches = [KernelMatch(config.game, config.opponent, child(self.seeds, GAMES, g),
                                    discount=config.gamma,
                                    stratified=config.train_layouts == "stratified",
                                    recent_cells=config.recent_cells)
                        for g in range(config.envs_per_worker)]
        self._set_lapse(0)  # until the server's weights say which version this is
        self.collector = BatchCollector(self.matches, config.t_max, config.action_filter)
        self.version = -1
        self.summary = WorkerSummary()
        self._client: Any = None
        self._closers: list[Callable[[], None]] = []
        self._loss_sums: list[UpdateStats] = []
        self._replayed_sums: list[UpdateStats] = []
        self._loss_frames = 0
        self._loss_since = time.monotonic()
        self._last_states: Any = None
        """The newest update's input planes, for the loss line's `network_health`."""
        self._said_unresponsive = False
        self._last_contact = time.monotonic()
        self._attempt = 0
        self._down_since: float | None = None
        # A3C-TP needs an episode length before the first episode ends; the game's cap is
        # the only honest guess, then the last finished episode's length.
        self._length_estimate = float(get_config(config.game).max_steps)
        self.keys = _client_keys(config.keys, config.key_name)
        self.act = self._actor()
        self.replay = (DemonstrationReplay(config.replay_capacity,
                                           (planes, board_size, board_size),
                                           generator(self.seeds, REPLAY))
                       if role == "demonstrator" and config.imitation_replay else None)
        """The frames this demonstrator imitated, for its replayed updates (`workers.replay`)."""

    def _actor(self) -> BatchActor:
        """What this worker acts with: the network (A3C), an expert agent or the planner
        (a demonstrator; `workers.actors`)."""
        if self.role != "demonstrator":
            return network_actor(self.model, self.rng)
        if self.config.demonstrator_agent is not None:
            actor: Any = ExpertActor(self.config, self.matches, self.seeds, self.rng)
        else:
            actor = PlannerActor(self.config, self.matches, self.model, self.seeds, self.rng,
                                 heartbeat=self._heartbeat,
                                 log=lambda line: self.log(f"{self.worker_id}: {line}"),
                                 planner_keys=_client_keys(
                                     self.config.planner_keys or self.config.keys,
                                     self.config.key_name))
        if self.config.demonstrator_plays < 1:
            actor = LearnerPlays(actor, self.model, self.config.demonstrator_plays,
                                 generator(self.seeds, LEARNER_PLAYS))
        self._closers.append(actor.close)
        return actor

    def _heartbeat(self) -> None:
        """Between a demonstrator's searches (a round can take a while): keep the server's
        last-seen time fresh."""
        if self._client is not None and \
                time.monotonic() - self._last_contact > self.config.heartbeat_s:
            self._client.heartbeat()
            self._last_contact = time.monotonic()

    # -- the loop -------------------------------------------------------------------------

    def _load(self, reply: WeightsReply | PushReply) -> None:
        """Play with the weights of ``reply`` (a WELCOME, WEIGHTS or PUSH_REPLY that has them)."""
        set_weights(self.model, reply.weights)
        self.version = reply.version
        self._set_lapse(reply.version, reply.trained_s, reply.trained_frames)

    def _set_lapse(self, version: int, trained_s: float = 0.0, trained_frames: int = 0) -> None:
        """The training opponents' lapse for weights of ``version``, sent ``trained_s`` and
        ``trained_frames`` into the run (`TrainConfig.opponent_lapse`)."""
        lapse = opponent_lapse_at(self.config, version, trained_s, trained_frames)
        for match in self.matches:
            match.lapse = lapse

    def _session(self, client: Any, should_stop: Callable[[], bool],
                 max_updates: int | None) -> None:
        """Register, then update until told to stop. Raises ServerTimeout when the server
        stops answering (the caller reconnects)."""
        welcome = client.register({"pid": os.getpid(), "role": self.role})
        self._load(welcome)
        self._last_contact = time.monotonic()
        s = self.summary

        def more() -> bool:
            return not should_stop() and (max_updates is None or s.updates < max_updates)

        while more():
            segments, grads, stats = self.play_and_learn()
            frames = sum(len(seg) for seg in segments)
            episodes = [report for seg in segments for report in seg.episodes]
            self._log_losses(stats, frames)
            self._push(client, grads, frames, episodes)
            s.frames += frames
            s.episodes += len(episodes)
            if self.replay is None:
                continue
            self.replay.add(segments)
            # Nothing to replay until a move passed the imitation gate (there may be none
            # for a while: quiet states against Static fail a q-gap gate).
            for _ in range(self.config.imitation_replay if self.replay.size else 0):
                if not more():
                    break
                grads, stats = self.replay_update()
                self._log_losses(stats, 0, replayed=True)
                if self._push(client, grads, 0, []):
                    s.replayed += 1

    def _push(self, client: Any, grads: Any, frames: int, episodes: list[dict]) -> bool:
        """Push one gradient and take what the reply brings (newer weights, or a pull);
        whether the server accepted it."""
        s = self.summary
        reply = client.push(self.version, grads, frames, episodes)
        self._last_contact = time.monotonic()
        self._attempt, self._down_since = 0, None  # a push answered: backoff over
        if reply.accepted:
            s.updates += 1
        else:
            s.refused += 1
            self.log(f"{self.worker_id}: push on version {self.version} refused: "
                     f"{reply.reason}")
        if reply.weights is not None:
            self._load(reply)
        elif reply.version != self.version:
            fresh = client.pull(self.version)
            if fresh is not None:
                self._load(fresh)
        else:  # the same weights, later: a time or frame schedule has still moved on
            self._set_lapse(self.version, reply.trained_s, reply.trained_frames)
        s.version = self.version
        return reply.accepted

    def replay_update(self) -> tuple[Any, UpdateStats]:
        """The gradient of one replayed demonstration update (`workers.replay`): as many
        stored frames as a fresh update has, the imitation term alone."""
        features, targets, allowed = self.replay.sample(self.config.t_max
                                                        * self.config.envs_per_worker)
        return compute_replay_gradients(self.model, features, targets, self.config,
                                        self.flat_grads,
                                        allowed if self.config.action_filter else None)

    def play_and_learn(self) -> tuple[list[Segment], Any, UpdateStats]:
        """One update's work without the server: a segment per game, then the gradient of
        the loss over all of them on the local network. The segments and the gradient are
        views of buffers the next call reuses (push them first)."""
        with self.model.precision_scope():
            segments = self.collector.collect(self.act)
        for seg in segments:
            if seg.done:
                self._length_estimate = float(seg.first_step + len(seg))
        rows = self.collector.rows(segments)
        self._last_states = rows[0]
        grads, stats = compute_batch_gradients(self.model, segments, self.config, self.role,
                                               self._length_estimate, self.flat_grads, rows)
        return segments, grads, stats

    def run(self, should_stop: Callable[[], bool] = lambda: False,
            max_updates: int | None = None, give_up_after_s: float | None = None
            ) -> WorkerSummary:
        """Work until ``should_stop()``, ``max_updates`` accepted pushes, or (when set) the
        server has been unreachable for ``give_up_after_s``."""
        from parameter_server.client import (ProtocolError, ServerClient, ServerError,
                                             ServerTimeout, reconnect_backoff)

        self._attempt, self._down_since = 0, None
        while not should_stop():
            client = ServerClient(self.server, self.role, self.worker_id,
                                  timeout_s=self.config.timeout_s, keys=self.keys)
            self._client = client
            try:
                self._session(client, should_stop, max_updates)
                return self.summary
            # A server that is gone, refuses our requests (ServerError) or sends what we
            # cannot read (ProtocolError: e.g. it was restarted with another model) is
            # retried with backoff on a fresh connection; the backoff grows until a push
            # is answered again.
            except (ServerTimeout, ServerError, ProtocolError) as exc:
                now = time.monotonic()
                if self._down_since is None:
                    self._down_since = now
                if give_up_after_s is not None and now - self._down_since > give_up_after_s:
                    raise
                delay = reconnect_backoff(self._attempt)
                self._attempt += 1
                self.summary.reconnects += 1
                self.log(f"{self.worker_id}: {exc}; reconnecting in {delay:.2f} s")
                _sleep_unless(should_stop, delay)
            finally:
                client.close()
        return self.summary


    def _log_losses(self, stats: UpdateStats, frames: int, replayed: bool = False) -> None:
        """Every LOSS_LOG_S, one line of the mean loss terms since the last line (the
        protocol carries episodes, not losses, so they live in the worker's log): of the
        updates on fresh segments, then, where there were any, of the replayed ones apart.
        Kept apart because their means differ in kind: a replayed update imitates frames
        that already passed the gate (its ``imitated`` is 1 behind the gate alone), so one
        mean over both would hide the fresh moves' gate pass share and mix an imitation
        loss on new states with one on states fitted before."""
        (self._replayed_sums if replayed else self._loss_sums).append(stats)
        self._loss_frames += frames
        now = time.monotonic()
        if now - self._loss_since < LOSS_LOG_S:
            return
        line = (f"{self.worker_id}: {len(self._loss_sums)} updates, "
                f"{self._loss_frames / max(now - self._loss_since, 1e-9):.0f} frames/s, version "
                f"{self.version}; mean losses: {_mean_terms(self._loss_sums)}")
        if self._replayed_sums:
            line += (f"; {len(self._replayed_sums)} replayed updates, mean losses: "
                     f"{_mean_terms(self._replayed_sums)}")
        if self._last_states is not None and _distinct_rows(self._last_states) > 1:
            line += self._health_note()  # (one board only says nothing of the network)
        self.log(line)
        self._loss_sums, self._replayed_sums = [], []
        self._loss_frames, self._loss_since = 0, now

    def _health_note(self) -> str:
        """The loss line's account of the network (`network_health` over the newest update's
        states), and once, when no dense unit responds to the board any more, a warning: a
        dead network fails silently otherwise (its games go on, its losses look steady)."""
        health = network_health(self.model, self._last_states)
        note = (f"; network: {health.responsive}/{health.units} dense units respond, logit "
                f"spread {health.logit_spread:.3g}")
        if health.responsive == 0 and not self._said_unresponsive:
            self._said_unresponsive = True
            self.log(f"{self.worker_id}: WARNING: the network no longer responds to its input "
                     f"at version {self.version}: none of its {health.units} dense units varies "
                     f"over {len(self._last_states)} states (dead ReLUs); its policy is one "
                     f"fixed distribution and no gradient reaches its convolutions, so it "
                     f"cannot learn again (docs/training.md, 'A network that stops "
                     f"responding')")
        return note

    def close(self) -> None:
        """Release what the worker holds besides its server connection (a planner client's
        ZeroMQ context, which would otherwise block the interpreter's exit)."""
        while self._closers:
            self._closers.pop()()

    def __enter__(self) -> Worker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _client_keys(directory: str | None, name: str) -> Any:
    """The CURVE client keys of a key folder, or None without one."""
    if directory is None:
        return None
    from transport.security import load_client_keys

    return load_client_keys(directory, name)


def _sleep_unless(should_stop: Callable[[], bool], seconds: float) -> None:
    end = time.monotonic() + seconds
    while not should_stop() and time.monotonic() < end:
        time.sleep(min(0.05, max(0.0, end - time.monotonic())))


def _distinct_rows(states: Any) -> int:
    """How many different input planes ``states`` ([B, planes, n, n]) holds."""
    return len(torch.unique(states.flatten(1), dim=0))
