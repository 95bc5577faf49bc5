"""``pi-a3c train``: the parameter server and every worker as separate OS processes on this
machine, supervised (a dead worker is restarted, up to a cap; a dead server is restarted from
its newest good checkpoint on the same endpoints, with a new epoch, up to the same cap and
after the same backoff, and the workers reconnect by themselves), with progress lines,
stopped cleanly at the deadline or on Ctrl-C, leaving a run directory behind::

    RUN_DIR/config.json         the TrainConfig of the run
    RUN_DIR/server.json         the server's bound endpoints (written by the server)
    RUN_DIR/metrics*.csv        metrics and episodes (the server's MetricsWriter)
    RUN_DIR/checkpoints/        ckpt-<version>.pt, periodic and final
    RUN_DIR/logs/<process>.log  each process's output
    RUN_DIR/eval.csv            evaluation during training (``eval_every_s``; workers/launch/eval_loop)
    RUN_DIR/stopped.json        why and where the run stopped (duration, max_frames, ...)

Processes come from a ``forkserver``: a clean helper process that imports torch, the game and
the worker code once, then forks each server and worker from that state. Children inherit
nothing from the supervisor (no ZeroMQ context, no torch threads: the helper never runs a
torch op), as with ``spawn``, but start in a fraction of a second instead of paying a torch
import each (seconds apiece on a busy 2-core machine, where it dominated a 60 s run).
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from parameter_server.protocol import TRAINING_ROLES

from ..config import TrainConfig, with_start_paths
from ..seeding import TRAIN_ORIGIN, WORKER_ORIGIN, worker_sequence
from .processes import process_alive, redirect_output, spawn_context, worker_main

SERVER_START_TIMEOUT_S = 60.0
"""Bound on the wait for the server's ``server.json`` (a cold torch import on a busy 2-core
machine takes seconds)."""
STOP_TIMEOUT_S = 20.0
"""Bound on the wait for each process to exit after SIGTERM before it is killed."""
RESTART_BACKOFF_S = (0.5, 10.0)
"""A dead worker is restarted after 0.5 s, 1 s, 2 s, ... (at most 10 s, jittered): a worker
that dies at once on every start must not burn its restarts in a second."""


def restart_delay(restarts: int) -> float:
    """Seconds before restart number ``restarts + 1`` of a worker slot."""
    from parameter_server.client import reconnect_backoff

    return reconnect_backoff(restarts, *RESTART_BACKOFF_S)


def exit_description(code: int | None, log: Path | None) -> str:
    """``exited (code 1): <the log's last line>`` or ``was killed (SIGKILL)``."""
    if code is not None and code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"exited (code {code}, killed by {name})"
    said = last_line(log) if log is not None and code else ""
    return f"exited (code {code})" + (f": {said}" if said else "")


def last_line(path: Path) -> str:
    """The last non-empty line of a log file ('' when there is none), for error messages
    that should say why a process ended rather than only where its log is."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(0, fh.tell() - 8192))
            lines = [ln.strip() for ln in fh.read().decode("utf-8", "replace").splitlines()]
    except OSError:
        return ""
    lines = [ln for ln in lines if ln]
    return lines[-1] if lines else ""


def serve_main(config: TrainConfig, run_dir: str, log_path: str | None = None,
               supervisor_pid: int | None = None,
               uptime_at: tuple[float, float] | None = None) -> None:
    """Entry point of the server process: the initial weights come from the network.
    ``uptime_at``, for a restarted server: the run's training time and the monotonic clock
    when it held (`parameter_server.stats.carried_uptime`)."""
    import torch

    torch.set_num_threads(1)
    if log_path is not None:
        redirect_output(log_path)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    make_server(config, run_dir, uptime_at).run(stop_event=_SupervisorGone(supervisor_pid))


def make_server(config: TrainConfig, run_dir: str,
                uptime_at: tuple[float, float] | None = None) -> Any:
    """The run's ParameterServer, bound (the local supervisor's and the Ray launcher's);
    ``uptime_at`` as `ParameterServer` takes it."""
    from env import get_config
    from transport.security import load_server_keys
    from parameter_server.server import ParameterServer

    from env.features import plane_count

    from ..config import init_path
    from ..model import initial_weights

    weights = initial_weights(get_config(config.game).board_size, config.terminal_prediction,
                              config.seed, plane_count(config.recent_cells), config.weight_init,
                              config.activation)
    return ParameterServer(weights, config.bind, config.stats_bind, Path(run_dir),
                           lr=config.lr, eps=config.adam_eps, weight_decay=config.weight_decay,
                           lr_decay_s=config.lr_decay_s, lr_decay_frames=config.lr_decay_frames,
                           max_staleness=config.max_staleness,
                           max_push_norm=config.max_push_norm,
                           checkpoint_every_s=config.checkpoint_every_s,
                           resume=Path(config.resume) if config.resume else None,
                           init_from=init_path(config),
                           keys=load_server_keys(config.keys) if config.keys else None,
                           insecure=config.insecure, uptime_at=uptime_at)


class _SupervisorGone:
    """A stop event for the server that fires when its supervisor has died."""

    def __init__(self, pid: int | None) -> None:
        self.pid = pid

    def is_set(self) -> bool:
        return self.pid is not None and not process_alive(self.pid)


def _worker_entry(config: TrainConfig, role: str, worker_id: str, server: str, seed: Any,
                  log_path: str | None, supervisor_pid: int) -> None:
    worker_main(config, role, worker_id, server, seed, log_path, supervisor_pid)


def _eval_entry(config: TrainConfig, endpoint: str, stats_endpoint: str | None, run_dir: str,
                log_path: str | None, supervisor_pid: int) -> None:
    from .eval_loop import eval_main

    eval_main(config, endpoint, stats_endpoint, run_dir, log_path, supervisor_pid)


def _final_eval_entry(config: TrainConfig, run_dir: str, log_path: str | None) -> None:
    from .eval_loop import final_eval_main

    final_eval_main(config, run_dir, log_path)


FINAL_EVAL_TIMEOUT_S = 900.0
"""Bound on the evaluation of a finished run's last checkpoint."""
WARM_UP_TIMEOUT_S = 900.0
"""Bound on compiling the run's kernels before its clock starts (`workers.launch.warm`): a cold
numba cache on a busy 2-core machine takes a few minutes."""


def _warm_up_entry(config: TrainConfig, log_path: str | None) -> None:
    from .warm import warm_up_run

    if log_path is not None:
        redirect_output(log_path)
    print(f"warm-up: kernels ready in {warm_up_run(config):.1f} s", flush=True)


@dataclass
class Slot:
    """One worker position: its process, and how often it has been restarted."""

    role: str
    worker_id: str
    index: int
    process: Any = None
    restarts: int = 0
    given_up: bool = False
    restart_at: float | None = None
    """When a dead worker's next start is due (monotonic), while it waits out its backoff."""


@dataclass
class ServerReadings:
    """What a launcher last read of its server's stats, and what its deaths cost: a
    restarted server goes on from the training time read here, and the updates it lost are
    at least the version read last minus the version it resumed at. The local supervisor's
    and the Ray launcher's."""

    version: int | None = None
    uptime_at: tuple[float, float] | None = None
    """The server's total training time at the last read, and the monotonic time of that
    read (one clock for every process of the machine; both launchers keep the server on
    their own node): `ParameterServer`'s ``uptime_at``."""
    restarts: int = 0
    updates_lost: int = 0

    def read(self, snap: Mapping[str, Any]) -> None:
        """Take a stats snapshot's version and training time (anything else ignored)."""
        if isinstance(snap.get("version"), int) and not isinstance(snap["version"], bool):
            self.version = snap["version"]
        total = snap.get("total_uptime_s")
        if (isinstance(total, (int, float)) and not isinstance(total, bool)
                and math.isfinite(total) and total >= 0):
            self.uptime_at = (float(total), time.monotonic())

    def resumed(self, version: int) -> tuple[int, int]:
        """A restarted server is back at ``version``: (updates lost, the version last
        seen before the death), counted into ``updates_lost``."""
        seen = self.version if self.version is not None else version
        lost = max(0, seen - version)
        self.updates_lost += lost
        self.version = version
        return lost, seen

    def next_restart(self, how: str, max_restarts: int, see: str) -> tuple[float, str]:
        """The server died (``how``): count a restart and return (the delay before it, the
        line that announces it); raise when it has used its ``max_restarts`` (``see``
        says where its log is). Both launchers restart their server through this."""
        if self.restarts >= max_restarts:
            raise RuntimeError(f"the parameter server {how}, and it has used its "
                               f"{max_restarts} restarts: {see}")
        delay = restart_delay(self.restarts)
        self.restarts += 1
        return delay, (f"the parameter server {how}; restart {self.restarts}/{max_restarts} "
                       f"from its newest checkpoint in {delay:.1f} s")

    def back(self, info: Mapping[str, Any]) -> str:
        """A restarted server answered with ``info`` (its ``server.json``): count the updates
        it lost and return the line that says so."""
        version = int(info.get("version", 0))
        lost, seen = self.resumed(version)
        return (f"the parameter server is back at version {version} (epoch "
                f"{info.get('epoch')}): at least {lost} updates lost (version {seen} was "
                f"the last seen); the workers reconnect by themselves")


def restart_config(config: TrainConfig, run_dir: Path, bind: str,
                   stats_bind: str | None) -> TrainConfig:
    """The config a dead server is restarted with (both launchers'): the addresses it bound,
    so that the workers' endpoint stays right, resuming from the run directory's newest
    checkpoint (the original ``resume`` while the run has none)."""
    has_checkpoint = any((Path(run_dir) / "checkpoints").glob("ckpt-*.pt"))
    return dataclasses.replace(config, bind=bind, stats_bind=stats_bind or config.stats_bind,
                               resume=str(run_dir) if has_checkpoint else config.resume)


@dataclass
class TrainSummary:
    """What a finished run leaves for the caller (and the tests)."""

    run_dir: Path
    endpoint: str
    stats_endpoint: str | None
    final_stats: dict[str, Any] | None
    restarts: dict[str, int] = field(default_factory=dict)
    elapsed_s: float = 0.0
    stop_reason: str = ""
    """``duration`` or ``max_frames`` (the budget was reached), ``interrupted`` (Ctrl-C),
    ``signal`` (SIGTERM), ``error``; also in ``RUN_DIR/stopped.json``."""
    server_restarts: int = 0
    updates_lost: int = 0
    """At least this many updates were lost to server deaths: the version last seen before
    each death minus the version its restart resumed at (the server may have applied more
    after the last look)."""


def progress_line(snap: dict[str, Any], elapsed_s: float,
                  actors: Mapping[str, Sequence[str]] | None = None) -> str:
    """One progress line from a stats snapshot: the A3C workers' episodes (the paper's
    curves leave the demonstrators out), then the demonstrators' updates, frames and
    episodes (their episodes are long: the planner rarely dies against a static opponent).
    With ``actors`` (the Ray launcher's worker actors by state: ``live``, ``pending``,
    ``lost``), how many are running and which are not."""
    roles = snap.get("roles", {})
    a3c = roles.get("a3c", {})
    demo = roles.get("demonstrator", {})
    recent = a3c.get("recent") or {}

    def pct(x: float | None) -> str:
        return "   -" if x is None else f"{100 * x:3.0f}%"

    return (f"[{elapsed_s:7.1f}s] v{snap.get('version', 0):<6d} "
            f"upd/s {snap.get('updates_per_s', 0.0):6.1f}  frames {snap.get('frames', 0):8d} "
            f"({snap.get('frames_per_s', 0.0):6.0f}/s)  a3c episodes {a3c.get('episodes', 0):5d} "
            f"win {pct(a3c.get('win_rate'))} suicide {pct(a3c.get('suicide_rate'))} "
            f"(last {recent.get('episodes', 0)}: win {pct(recent.get('win_rate'))} "
            f"suicide {pct(recent.get('suicide_rate'))})  demo updates "
            f"{demo.get('accepted', 0)} frames {demo.get('frames', 0)} episodes "
            f"{demo.get('episodes', 0)}" + ("" if actors is None else "  " + actors_note(actors)))


def actors_note(actors: Mapping[str, Sequence[str]]) -> str:
    """``actors live 2 pending 1 (demo-0) lost 0``: the ids of those not running."""
    def ids(key: str) -> str:
        names = list(actors.get(key, ()))
        return f"{len(names)}" + (f" ({', '.join(names)})" if names else "")
    return (f"actors live {len(actors.get('live', ()))} pending {ids('pending')} "
            f"lost {ids('lost')}")


class NoWorkersLeft(RuntimeError):
    """Every worker of a run died and used its restarts: training cannot go on."""


class Supervisor:
    """Starts, watches and stops one training run (see the module docstring)."""

    def __init__(self, config: TrainConfig, echo: Callable[[str], None] = print) -> None:
        config = with_start_paths(config)
        if config.workers + config.demonstrators < 1:
            raise ValueError("train needs at least one worker (--workers or --demonstrators); "
                             "to serve a checkpoint alone, run pi-a3c server --resume")
        self.config = config
        self.echo = echo
        self.run_dir = Path(config.run_dir or f"runs/train-{time.strftime('%Y%m%d-%H%M%S')}")
        self.logs = self.run_dir / "logs"
        self.server: Any = None
        self.endpoint = ""
        self.stats_endpoint: str | None = None
        self.readings = ServerReadings()
        """The server's version and training time at the last stats read, its restarts and
        the updates they lost."""
        from transport.security import check_bind

        check_bind(config.bind, config.keys, config.insecure, "parameter server")
        check_bind(config.stats_bind, config.keys, config.insecure, "stats socket")
        self.client_keys: Any = None
        if config.keys is not None:  # a missing key fails here, not in every process
            from transport.security import load_client_keys, load_server_keys

            load_server_keys(config.keys)
            self.client_keys = load_client_keys(config.keys, config.key_name)
        self.slots = ([Slot("a3c", f"a3c-{i}", i) for i in range(config.workers)]
                      + [Slot("demonstrator", f"demo-{i}", config.workers + i)
                         for i in range(config.demonstrators)])
        if config.eval_every_s > 0:  # restarted like a worker, so it lives in a slot too
            from .eval_loop import EVAL_ROLE

            self.slots.append(Slot(EVAL_ROLE, "evaluator", len(self.slots)))

    # -- processes ------------------------------------------------------------------------

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) every kernel of the run in a process of its
        own before the budget's clock starts (`workers.launch.warm`), so that no worker compiles
        inside the budget. A warm-up that fails or hangs is reported and the run goes on:
        the workers compile for themselves then, and any real error shows in their logs."""
        log = self.logs / "warm-up.log"
        began = time.monotonic()
        process = spawn_context().Process(target=_warm_up_entry, name="warm-up",
                                          args=(self.config, str(log)))
        process.start()
        process.join(WARM_UP_TIMEOUT_S)
        if process.is_alive():
            process.kill()
            process.join(5.0)
            self.echo(f"warm-up: not done in {WARM_UP_TIMEOUT_S:.0f} s; starting without it "
                      f"(the workers compile what is left inside the budget)")
        elif process.exitcode != 0:
            self.echo(f"warm-up: {exit_description(process.exitcode, log)}; starting without "
                      f"it (see {log})")
        elif time.monotonic() - began > 10.0:  # a cold cache: say where the time went
            self.echo(f"warm-up: compiled the run's kernels in {time.monotonic() - began:.0f} s "
                      f"(numba caches them for later runs)")

    def _start_server(self, config: TrainConfig | None = None,
                      uptime_at: tuple[float, float] | None = None) -> dict[str, Any]:
        info_path = self.run_dir / "server.json"
        if info_path.exists():
            info_path.unlink()  # a stale one from an earlier run must not be mistaken for ours
        self.server = spawn_context().Process(
            target=serve_main, name="server",
            args=(config or self.config, str(self.run_dir), str(self.logs / "server.log"),
                  os.getpid(), uptime_at))
        self.server.start()
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        while True:
            if info_path.exists():
                try:
                    info = json.loads(info_path.read_text())
                except json.JSONDecodeError:
                    info = None  # written atomically, so only a foreign file gets here
                if info and info.get("pid") == self.server.pid:
                    break
            if not self.server.is_alive():
                raise RuntimeError(f"the parameter server exited at start (code "
                                   f"{self.server.exitcode}): {self._server_said()}see "
                                   f"{self.logs / 'server.log'}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the parameter server did not come up within "
                                   f"{SERVER_START_TIMEOUT_S:.0f} s; see "
                                   f"{self.logs / 'server.log'}")
            time.sleep(0.05)
        self.endpoint = info["endpoint"]
        self.stats_endpoint = info.get("stats_endpoint")
        return info

    def _restart_server(self) -> None:
        """Bring a dead server back (see the module doc), or raise when it used its
        restarts. The workers keep the endpoint they were given, so the new server binds the
        same addresses; it resumes from the run directory's newest checkpoint that passes its
        checks (the original ``resume`` while the run has none)."""
        cfg = self.config
        how = exit_description(self.server.exitcode, self.logs / "server.log")
        delay, line = self.readings.next_restart(
            how, cfg.max_restarts, f"{self._server_said()}see {self.logs / 'server.log'}")
        self.echo(line)
        time.sleep(delay)
        again = restart_config(cfg, self.run_dir, self.endpoint, self.stats_endpoint)
        try:
            # The new server's training time goes on from the last stats read: the time
            # since (training, then the crash and the restart) counts as the budget counts it.
            info = self._start_server(again, uptime_at=self.readings.uptime_at)
        except RuntimeError as exc:
            if self.server.is_alive():
                raise
            self.echo(f"the restarted parameter server failed: {exc}")
            return  # still dead: the loop's next turn restarts it again, after more backoff
        self.echo(self.readings.back(info))

    def _server_said(self) -> str:
        line = last_line(self.logs / "server.log")
        return f"{line}; " if line else ""

    def _start_worker(self, slot: Slot) -> None:
        if slot.worker_id == "evaluator":
            slot.process = spawn_context().Process(
                target=_eval_entry, name="evaluator",
                args=(self.config, self.endpoint, self.stats_endpoint, str(self.run_dir),
                      str(self.logs / "evaluator.log"), os.getpid()))
            slot.process.start()
            return
        # Streams keyed by (run seed, slot name, restarts): a restarted worker plays new
        # games, and no two slots share one (`workers.seeding`).
        seed = worker_sequence(self.config.seed, TRAIN_ORIGIN, slot.worker_id, slot.restarts)
        slot.process = spawn_context().Process(
            target=_worker_entry, name=slot.worker_id,
            args=(self.config, slot.role, slot.worker_id, self.endpoint, seed,
                  str(self.logs / f"{slot.worker_id}.log"), os.getpid()))
        slot.process.start()

    def _check_workers(self) -> None:
        """Restart dead workers after their backoff; raise when none is left."""
        now = time.monotonic()
        for slot in self.slots:
            p = slot.process
            if slot.given_up or p is None:
                continue
            if slot.restart_at is not None:
                if now >= slot.restart_at:
                    slot.restart_at = None
                    self._start_worker(slot)
                continue
            if p.is_alive():
                continue
            log = self.logs / f"{slot.worker_id}.log"
            how = exit_description(p.exitcode, log)
            if slot.restarts >= self.config.max_restarts:
                slot.given_up = True
                self.echo(f"{slot.worker_id} {how}; it has used its "
                          f"{self.config.max_restarts} restarts (log {log})")
                continue
            slot.restarts += 1
            delay = restart_delay(slot.restarts - 1)
            slot.restart_at = now + delay
            self.echo(f"{slot.worker_id} {how}; restart "
                      f"{slot.restarts}/{self.config.max_restarts} in {delay:.1f} s")
        # The evaluator (a slot too) trains nothing: without workers the run is over.
        workers = [s for s in self.slots if s.role in TRAINING_ROLES]
        if workers and all(s.given_up for s in workers):
            raise NoWorkersLeft(
                f"no worker left: all {len(workers)} exited and used their "
                f"{self.config.max_restarts} restarts; training stopped (see "
                f"{self.logs}/*.log)")

    def _stop_all(self) -> None:
        procs = [s.process for s in self.slots if s.process is not None]
        _terminate(procs)
        if self.server is not None:
            # The server writes its final metrics and checkpoint on SIGTERM.
            _terminate([self.server])

    # -- the run --------------------------------------------------------------------------

    def _snapshot(self) -> dict[str, Any] | None:
        if self.stats_endpoint is None:
            return None
        from parameter_server.client import ServerTimeout, read_stats

        try:
            snap = read_stats(self.stats_endpoint, timeout_s=min(5.0, self.config.timeout_s),
                              keys=self.client_keys)
        except ServerTimeout:
            return None
        self.readings.read(snap)
        return snap

    def run(self) -> TrainSummary:
        """Train until ``duration_s`` (or Ctrl-C / SIGTERM); returns the final stats."""
        cfg = self.config
        self.logs.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
        self._warm_up()
        start = time.monotonic()
        stop = {"now": False}
        previous = signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
        final: dict[str, Any] | None = None
        reason = "signal"
        try:
            self._start_server()
            self.echo(f"server {self.endpoint} (stats {self.stats_endpoint}); "
                      f"{cfg.workers} a3c + {cfg.demonstrators} demonstrator workers"
                      + (f" + an evaluator every {cfg.eval_every_s:g} s"
                         if cfg.eval_every_s > 0 else "") + f"; run dir {self.run_dir}")
            for slot in self.slots:
                self._start_worker(slot)
            next_progress = start + cfg.progress_every_s
            next_look = start
            while not stop["now"]:
                now = time.monotonic()
                if cfg.duration_s is not None and now - start >= cfg.duration_s:
                    reason = "duration"
                    break
                if not self.server.is_alive():
                    self._restart_server()
                    continue
                if now >= next_look:  # the frame budget, and the version a death would cost
                    next_look = now + 1.0
                    snap = self._snapshot()
                    if (cfg.max_frames is not None and snap is not None
                            and snap.get("frames", 0) >= cfg.max_frames):
                        reason = "max_frames"
                        break
                self._check_workers()
                if now >= next_progress:
                    snap = self._snapshot()
                    if snap is not None:
                        self.echo(progress_line(snap, now - start))
                    next_progress = now + cfg.progress_every_s
                time.sleep(0.1)
            final = self._snapshot()
            if final is not None:
                self.echo(progress_line(final, time.monotonic() - start))
        except KeyboardInterrupt:
            reason = "interrupted"
            self.echo("interrupted: stopping workers and server")
        except BaseException:
            reason = "error"
            raise
        finally:
            # A second Ctrl-C must not cut the orderly stop short (the server's final
            # checkpoint); every wait in it is bounded, then stragglers are killed.
            previous_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
            try:
                self._stop_all()
            finally:
                signal.signal(signal.SIGINT, previous_int)
                signal.signal(signal.SIGTERM, previous)
                self._write_stopped(reason, final, time.monotonic() - start)
        if cfg.eval_every_s > 0 and reason in ("duration", "max_frames"):
            self._final_evaluation()
        return TrainSummary(self.run_dir, self.endpoint, self.stats_endpoint, final,
                            {s.worker_id: s.restarts for s in self.slots},
                            time.monotonic() - start, reason, self.readings.restarts,
                            self.readings.updates_lost)

    def _write_stopped(self, reason: str, final: dict[str, Any] | None, elapsed_s: float
                       ) -> None:
        """``stopped.json``: how this session ended, for the experiment runner and people."""
        info = {"reason": reason, "elapsed_s": elapsed_s, "time": time.time(),
                "version": (final or {}).get("version"), "frames": (final or {}).get("frames"),
                "server_restarts": self.readings.restarts,
                "updates_lost": self.readings.updates_lost}
        (self.run_dir / "stopped.json").write_text(json.dumps(info, indent=2) + "\n")

    def _final_evaluation(self) -> None:
        """The finished run's last checkpoint, evaluated at full priority (training is over)
        in a child process: the supervisor itself never imports torch."""
        proc = spawn_context().Process(target=_final_eval_entry, name="final-eval",
                              args=(self.config, str(self.run_dir),
                                    str(self.logs / "evaluator.log")))
        proc.start()
        proc.join(FINAL_EVAL_TIMEOUT_S)
        if proc.is_alive():
            _terminate([proc])
            self.echo(f"the final evaluation took over {FINAL_EVAL_TIMEOUT_S:.0f} s; stopped")
        elif proc.exitcode != 0:
            self.echo(f"the final evaluation failed (code {proc.exitcode}); see "
                      f"{self.logs / 'evaluator.log'}")


def _terminate(procs: list[Any]) -> None:
    """SIGTERM, then wait (bounded), then SIGKILL whatever is left."""
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            p.kill()
            p.join(5.0)


def train(config: TrainConfig, echo: Callable[[str], None] = print) -> TrainSummary:
    """Run `Supervisor` for ``config``."""
    return Supervisor(config, echo).run()


def run_workers(config: TrainConfig, role: str, server: str, count: int, id_prefix: str,
                seed: int, echo: Callable[[str], None] = print) -> int:
    """``pi-a3c worker --count N``: N worker processes of one role against a server that runs
    elsewhere; each restarted when it dies (up to ``max_restarts``). Returns once all have
    stopped (Ctrl-C / SIGTERM stops them); the exit code is 0 unless one gave up."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if count == 1:
        worker_main(config, role, id_prefix, server,
                    worker_sequence(seed, WORKER_ORIGIN, id_prefix))
        return 0
    slots = [Slot(role, f"{id_prefix}-{i}", i) for i in range(count)]
    stop = {"now": False}
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))

    def start(slot: Slot) -> None:
        slot.process = spawn_context().Process(
            target=_worker_entry, name=slot.worker_id,
            args=(config, role, slot.worker_id, server,
                  worker_sequence(seed, WORKER_ORIGIN, slot.worker_id, slot.restarts),
                  None, os.getpid()))
        slot.process.start()

    try:
        for slot in slots:
            start(slot)
        echo(f"{count} {role} workers -> {server}")
        while not stop["now"] and not all(s.given_up for s in slots):
            now = time.monotonic()
            for slot in slots:
                if slot.given_up:
                    continue
                if slot.restart_at is not None:
                    if now >= slot.restart_at:
                        slot.restart_at = None
                        start(slot)
                    continue
                if slot.process.is_alive():
                    continue
                how = exit_description(slot.process.exitcode, None)
                if slot.restarts >= config.max_restarts:
                    slot.given_up = True
                    echo(f"{slot.worker_id} {how}; no restarts left")
                    continue
                slot.restarts += 1
                delay = restart_delay(slot.restarts - 1)
                slot.restart_at = now + delay
                echo(f"{slot.worker_id} {how}; restart {slot.restarts}/{config.max_restarts} "
                     f"in {delay:.1f} s")
            time.sleep(0.2)
        if all(s.given_up for s in slots):
            echo(f"no {role} worker left: all {count} exited and used their "
                 f"{config.max_restarts} restarts")
    except KeyboardInterrupt:
        pass
    finally:
        _terminate([s.process for s in slots if s.process is not None])
        signal.signal(signal.SIGTERM, previous)
    return 1 if any(s.given_up for s in slots) else 0
