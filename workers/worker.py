"""One worker process: play, compute a gradient on the local network, push it, load the
weights that come back, and start over; reconnect with backoff when the server goes away.

Roles (paper, section 4.1): ``a3c`` acts by sampling the actor head; ``demonstrator`` acts
with the shallow MCTS planner and adds the planner-imitation loss, its A3C loss computed on the
planner's actions. Both report finished episodes with their pushes.
"""
from __future__ import annotations

import os
import signal
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch

from env import get_config
from env.state import State

from .config import ROLES, TrainConfig
from .losses import visit_share_targets
from .model import FlatGradients, WeightsMismatch, build_model, set_weights
from .rollout import (BatchActor, BatchCollector, Choices, KernelMatch, Segment, network_actor,
                      policy_probabilities)
from .seeding import (ACTING, EXPERT, GAMES, PLANNER, as_sequence, child, generator,
                      int_seed)
from .update import UpdateStats, compute_batch_gradients


LOSS_LOG_S = 30.0
"""Seconds between a worker's log lines of mean loss terms."""
PLANNER_RETRY_S = 30.0
"""After a planner-service failure, a demonstrator plans in-process this long before it
tries the service again."""


@dataclass
class WorkerSummary:
    """What one `Worker.run` did (for tests, logs and the exit line)."""

    updates: int = 0
    refused: int = 0
    frames: int = 0
    episodes: int = 0
    reconnects: int = 0
    version: int = -1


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
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        self.config = config
        self.role = role
        self.worker_id = worker_id
        self.server = server
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.seeds = as_sequence(seed)
        self.rng = generator(self.seeds, ACTING)
        self.model = build_model(get_config(config.game).board_size,
                                 config.terminal_prediction).use_channels_last().use_precision(
            config.precision, config.envs_per_worker)
        self.arithmetic = (f"{config.envs_per_worker} game(s), "
                           f"{'bf16' if self.model.bf16 else 'fp32'}")
        """What the worker computes with, for its first log line (``auto`` resolved)."""
        # Gradients land in one flat vector that is pushed as it is (no per-push packing).
        self.flat_grads = FlatGradients(self.model)
        self.matches = [KernelMatch(config.game, config.opponent, child(self.seeds, GAMES, g),
                                    discount=config.gamma)
                        for g in range(config.envs_per_worker)]
        self.collector = BatchCollector(self.matches, config.t_max, config.action_filter)
        self.version = -1
        self.summary = WorkerSummary()
        self._client: Any = None
        self._closers: list[Callable[[], None]] = []
        self._loss_sums: list[UpdateStats] = []
        self._loss_frames = 0
        self._loss_since = time.monotonic()
        self._last_contact = time.monotonic()
        self._attempt = 0
        self._down_since: float | None = None
        # A3C-TP needs an episode length before the first episode ends; the game's cap is
        # the only honest guess, then the last finished episode's length.
        self._length_estimate = float(get_config(config.game).max_steps)
        self.keys = _client_keys(config.keys, config.key_name)
        if role != "demonstrator":
            self.act = network_actor(self.model, self.rng)
        elif config.demonstrator_agent is not None:
            self.act = self._expert_actor()
        else:
            self.act = self._planner_actor()

    # -- acting ---------------------------------------------------------------------------

    def _planner_actor(self) -> BatchActor:
        from planner_service.mcts import MCTSConfig, search

        cfg = self.config
        settings = MCTSConfig(rollouts=cfg.rollouts, depth=cfg.depth,
                              hot_rollouts=cfg.hot_rollouts,
                              rollout_policy=cfg.rollout_policy,
                              seed=int_seed(self.seeds, PLANNER))
        policy_fn = (policy_probabilities(self.model) if cfg.rollout_policy == "policy"
                     else None)

        def plan_here(state: State, agent_id: int) -> Any:
            return search(state, agent_id, settings, self.rng, policy_fn)

        def heartbeat() -> None:
            # A search can take a while; keep the server's last-seen time fresh.
            if self._client is not None and \
                    time.monotonic() - self._last_contact > cfg.heartbeat_s:
                self._client.heartbeat()
                self._last_contact = time.monotonic()

        def plan_all_here(requests: list[tuple[State, int]]) -> list[Any]:
            plans = []
            for state, agent_id in requests:
                plans.append(plan_here(state, agent_id))
                heartbeat()
            return plans

        plan_all = plan_all_here
        if cfg.planner is not None:
            from planner_service.client import PlannerClient, PlannerError

            planner = PlannerClient(cfg.planner, timeout_s=cfg.timeout_s, settings=settings,
                                    keys=_client_keys(cfg.planner_keys or cfg.keys,
                                                      cfg.key_name))
            self._closers.append(planner.close)

            retry_at = [0.0]

            def plan_all(requests: list[tuple[State, int]]) -> list[Any]:
                # Every game's move is asked at once (several requests in flight, which the
                # service's planners work on side by side). A planner service that fails or
                # is late does not stop the worker: it plans in-process for PLANNER_RETRY_S,
                # then tries the service again.
                if time.monotonic() < retry_at[0]:
                    return plan_all_here(requests)
                try:
                    plans = planner.plan_many(requests)
                except PlannerError as exc:
                    retry_at[0] = time.monotonic() + PLANNER_RETRY_S
                    self.log(f"{self.worker_id}: planner service: {exc}; planning in-process "
                             f"for {PLANNER_RETRY_S:.0f} s")
                    return plan_all_here(requests)
                heartbeat()
                return plans

        soft = cfg.imitation_target == "visits"

        def act(features: torch.Tensor, games: list[int], allowed: np.ndarray | None = None
                ) -> list[int] | Choices:
            requests = [(self.matches[g].state, self.matches[g].learner) for g in games]
            plans = plan_all(requests)
            if allowed is None:
                actions = [int(p.action) for p in plans]
            else:
                actions = [filtered_choice(p, allowed[k]) for k, p in enumerate(plans)]
            if not soft:
                return actions
            return Choices(actions, visit_targets(plans, actions, allowed))
        return act

    def _expert_actor(self) -> BatchActor:
        """A demonstrator that acts with, and so imitates, an agent (`demonstrator_agent`,
        e.g. ``rule-based``) in the learner's seat of each game instead of the planner: one
        agent per game, re-seated and reset when that game's episode changes."""
        from env.agents import ask, make_agent
        from env.observe import observe

        cfg = self.config
        experts = [make_agent(cfg.demonstrator_agent, seed=int_seed(self.seeds, GAMES, g,
                                                                    EXPERT))
                   for g in range(len(self.matches))]
        seated = [-1] * len(self.matches)  # the episode each game's agent was reset for

        def act(features: torch.Tensor, games: list[int], allowed: np.ndarray | None = None
                ) -> list[int]:
            actions = []
            for k, g in enumerate(games):
                match, expert = self.matches[g], experts[g]
                if seated[g] != match.episodes:
                    expert.init_agent(match.learner, match.config)
                    expert.reset()
                    seated[g] = match.episodes
                state = match.state
                obs = observe(state, match.learner)
                a = int(ask(expert, obs, state))
                if allowed is not None and not allowed[k][a]:
                    # The filter knows better: a uniformly drawn allowed action instead.
                    a = int(self.rng.choice(np.flatnonzero(allowed[k])))
                actions.append(a)
            return actions
        return act

    # -- the loop -------------------------------------------------------------------------

    def _load(self, version: int, weights: dict[str, np.ndarray]) -> None:
        set_weights(self.model, weights)
        self.version = version

    def _session(self, client: Any, should_stop: Callable[[], bool],
                 max_updates: int | None) -> None:
        """Register, then update until told to stop. Raises ServerTimeout when the server
        stops answering (the caller reconnects)."""
        welcome = client.register({"pid": os.getpid(), "role": self.role})
        self._load(welcome.version, welcome.weights)
        self._last_contact = time.monotonic()
        s = self.summary
        while not should_stop() and (max_updates is None or s.updates < max_updates):
            segments, grads, stats = self.play_and_learn()
            frames = sum(len(seg) for seg in segments)
            episodes = [report for seg in segments for report in seg.episodes]
            self._log_losses(stats, frames)
            reply = client.push(self.version, grads, frames, episodes)
            self._last_contact = time.monotonic()
            self._attempt, self._down_since = 0, None  # a push answered: backoff over
            s.frames += frames
            s.episodes += len(episodes)
            if reply.accepted:
                s.updates += 1
            else:
                s.refused += 1
                self.log(f"{self.worker_id}: push on version {self.version} refused: "
                         f"{reply.reason}")
            if reply.weights is not None:
                self._load(reply.version, reply.weights)
            elif reply.version != self.version:
                fresh = client.pull(self.version)
                if fresh is not None:
                    self._load(fresh.version, fresh.weights)
            s.version = self.version

    def play_and_learn(self) -> tuple[list[Segment], Any, UpdateStats]:
        """One update's work without the server: a segment per game, then the gradient of
        the loss over all of them on the local network. The segments and the gradient are
        views of buffers the next call reuses (push them first)."""
        with self.model.precision_scope():
            segments = self.collector.collect(self.act)
        for seg in segments:
            if seg.done:
                self._length_estimate = float(seg.first_step + len(seg))
        grads, stats = compute_batch_gradients(self.model, segments, self.config, self.role,
                                               self._length_estimate, self.flat_grads,
                                               self.collector.rows(segments))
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


    def _log_losses(self, stats: UpdateStats, frames: int) -> None:
        """Every LOSS_LOG_S, one line of the mean loss terms since the last line (the
        protocol carries episodes, not losses, so they live in the worker's log)."""
        self._loss_sums.append(stats)
        self._loss_frames += frames
        now = time.monotonic()
        if now - self._loss_since < LOSS_LOG_S:
            return
        means = np.mean(np.array(self._loss_sums, dtype=np.float64), axis=0)
        terms = " ".join(f"{name} {value:.4f}" for name, value in zip(UpdateStats._fields, means))
        self.log(f"{self.worker_id}: {len(self._loss_sums)} updates, "
                 f"{self._loss_frames / (now - self._loss_since):.0f} frames/s, version "
                 f"{self.version}; mean losses: {terms}")
        self._loss_sums, self._loss_frames, self._loss_since = [], 0, now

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


def visit_targets(plans: Sequence[Any], actions: Sequence[int],
                  allowed: np.ndarray | None = None) -> np.ndarray:
    """[B, 6] float32: each search's visit counts as shares (the soft imitation target),
    restricted to the allowed actions when the filter is on. A search with no visits left
    (none allowed, or no simulation) gives the one-hot of the action taken."""
    return visit_share_targets([p.visits for p in plans], actions, allowed)


def filtered_choice(result: Any, allowed: np.ndarray) -> int:
    """The planner's action if the action filter allows it, else the allowed action the
    search visited most (ties: higher Q, then the lower action), as the search itself ranks."""
    if allowed[int(result.action)]:
        return int(result.action)
    ok = np.flatnonzero(allowed)
    return int(max(ok, key=lambda a: (result.visits[a], result.q_values[a], -a)))


def _sleep_unless(should_stop: Callable[[], bool], seconds: float) -> None:
    end = time.monotonic() + seconds
    while not should_stop() and time.monotonic() < end:
        time.sleep(min(0.05, max(0.0, end - time.monotonic())))


def worker_main(config: TrainConfig, role: str, worker_id: str, server: str,
                seed: int | np.random.SeedSequence,
                log_path: str | None = None, supervisor_pid: int | None = None) -> None:
    """Entry point of a worker OS process (``pi-a3c worker`` and the `train` supervisor).

    One torch thread: the workers are the parallelism, and threads fighting over the same
    cores make every worker slower. SIGTERM and SIGINT finish the current update and exit;
    with ``supervisor_pid`` the worker also exits when that process is gone, so a killed
    supervisor leaves no orphans reconnecting forever."""
    torch.set_num_threads(1)
    if log_path is not None:
        _redirect_output(log_path)
    stop = {"now": False}

    def _stop(signum: int, frame: Any) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    with Worker(config, role, worker_id, server, seed) as worker:
        worker.log(f"{worker_id}: {role} worker (pid {os.getpid()}, {worker.arithmetic}) -> "
                   f"{server}")
        try:
            s = worker.run(lambda: stop["now"] or (supervisor_pid is not None
                                                   and not process_alive(supervisor_pid)))
        except WeightsMismatch as exc:
            worker.log(f"{worker_id}: the server's weights do not fit this network ({exc}); "
                       f"check --game and --terminal-prediction")
            raise SystemExit(2) from None
    worker.log(f"{worker_id}: stopped after {s.updates} updates ({s.refused} refused), "
               f"{s.frames} frames, {s.episodes} episodes, version {s.version}")


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` exists. Children of a forkserver cannot use their parent pid
    for this (their parent is the fork server, which outlives the supervisor while they run),
    so the supervisor's own pid is passed down and probed with signal 0."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _redirect_output(path: str) -> None:
    fh = open(path, "a", buffering=1)
    os.dup2(fh.fileno(), 1)
    os.dup2(fh.fileno(), 2)
    sys.stdout = sys.stderr = fh
