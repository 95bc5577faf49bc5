"""Evaluation during training: a separate, low-priority process that, every
``TrainConfig.eval_every_s`` seconds, pulls the server's current weights over the ordinary
worker protocol (HELLO once, then PULL), plays ``eval_games`` fresh games per acting mode
(greedy and sampled) against the run's opponent with `workers.evaluate`, and appends one row
per mode to ``RUN_DIR/eval.csv``.

Training-episode win rates are noisy and include exploration (and, for demonstrators, the
planner's play); this curve is the policy's own, measured on games it does not learn from.

A round is skipped when the version has not moved since the last one, so the versions in the
file only increase. Each row carries the server's counters read just before the weights were
pulled: training time (``time_s``, a resumed run's earlier sessions included), env frames in
total and per role, and updates applied in total and per role. ``suicides`` is whatever
`workers.evaluate` counts as one (the episode outcome's suicide flag).

After a run that reached its budget the supervisor also evaluates the final checkpoint
(`final_evaluation`), so the last row describes the weights the run ended with.
"""
from __future__ import annotations

import csv
import io
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from parameter_server.protocol import TRAINING_ROLES

from env.board import START_LAYOUTS

from ..config import TrainConfig
from .processes import process_alive, redirect_output

EVAL_ROLE = "evaluator"
"""The evaluator's role in the server's stats (it pulls weights, never pushes)."""
EVAL_FILE = "eval.csv"
EVAL_COLUMNS = (
    "version", "time_s", "wall_time", "frames", "a3c_frames", "demonstrator_frames",
    "updates", "a3c_updates", "demonstrator_updates", "mode", "games", "wins", "ties",
    "losses", "win_rate", "tie_rate", "loss_rate", "suicides", "suicide_rate", "mean_reward",
    "mean_length", "seed", "eval_s", "final", "suicides_blast", "suicide_blast_rate",
    "game", *(f"{key}_{layout}" for layout in START_LAYOUTS
              for key in ("games", "wins", "win_rate")),
)


def eval_seed(run_seed: int, round_index: int) -> int:
    """Seed of evaluation round ``round_index``: fresh boards every round, the same ones for
    every variant of an experiment that uses the same run seed."""
    return int(np.random.SeedSequence([int(run_seed), int(round_index), 0xE7A1])
               .generate_state(1)[0])


def counters_of(snapshot: Mapping[str, Any] | None) -> dict[str, Any]:
    """The row's counter columns from a stats snapshot (blank without one)."""
    if not snapshot:
        return {"time_s": None, "frames": None, "updates": None,
                **{f"{r}_{k}": None for r in TRAINING_ROLES for k in ("frames", "updates")}}
    roles = snapshot.get("roles", {})
    out = {"time_s": snapshot.get("total_uptime_s", snapshot.get("uptime_s")),
           "frames": snapshot.get("frames"), "updates": snapshot.get("updates")}
    for role in TRAINING_ROLES:
        summary = roles.get(role, {})
        out[f"{role}_frames"] = summary.get("frames", 0)
        out[f"{role}_updates"] = summary.get("accepted", 0)
    return out


def counters_of_checkpoint(counters: Mapping[str, Any]) -> dict[str, Any]:
    """The same columns from a checkpoint's saved counters (``StatsBook.to_state``)."""
    roles = counters.get("roles", {})
    return counters_of({
        "total_uptime_s": counters.get("uptime_s"), "frames": counters.get("frames"),
        "updates": counters.get("updates"),
        "roles": {r: {"frames": t.get("frames", 0), "accepted": t.get("accepted", 0)}
                  for r, t in roles.items()}})


def eval_rows(version: int, counters: Mapping[str, Any], results: Iterable[Any], seed: int,
              eval_s: float, final: bool = False, wall_time: float | None = None
              ) -> list[dict[str, Any]]:
    """One row per `EvalResult` (pure)."""
    rows = []
    for r in results:
        d = r.to_dict()
        rows.append({"version": version, **counters,
                     "wall_time": time.time() if wall_time is None else wall_time,
                     **{k: d[k] for k in ("mode", "games", "wins", "ties", "losses",
                                          "win_rate", "tie_rate", "loss_rate", "suicides",
                                          "suicide_rate", "mean_reward", "mean_length",
                                          "suicides_blast", "suicide_blast_rate",
                                          "game")},
                     **{k: v for k, v in d.items() if k.startswith(("games_", "wins_",
                                                                    "win_rate_"))},
                     "seed": seed, "eval_s": eval_s, "final": int(final)})
    return rows


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.13g}" if np.isfinite(value) else ""
    return str(value)


def append_rows(path: Path, rows: list[Mapping[str, Any]]) -> None:
    """Append ``rows`` (header first when the file is new) with ONE write on an O_APPEND
    descriptor, so a process stopped by a signal never leaves half a row behind."""
    if not rows:
        return
    out = io.StringIO()
    writer = csv.writer(out)
    columns = EVAL_COLUMNS
    if not path.exists() or path.stat().st_size == 0:
        writer.writerow(EVAL_COLUMNS)
    else:  # a file begun by an older version keeps its columns
        with path.open(newline="") as fh:
            columns = tuple(next(csv.reader(fh), EVAL_COLUMNS))
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, out.getvalue().encode())
    finally:
        os.close(fd)


def read_rows(path: Path) -> list[dict[str, str]]:
    """The rows of an ``eval.csv`` (empty when there is none)."""
    if not Path(path).is_file():
        return []
    with Path(path).open(newline="") as fh:
        return list(csv.DictReader(fh))


def drop_rows_after(path: Path, version: int) -> int:
    """Remove rows of versions above ``version`` (a run resumed from an older checkpoint:
    those weights are gone, and the file's versions must keep increasing). Returns how many
    were dropped; the file is replaced atomically."""
    rows = read_rows(path)
    keep = [r for r in rows if int(r["version"]) <= version]
    if len(keep) == len(rows):
        return 0
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=EVAL_COLUMNS, restval="", extrasaction="ignore")
    writer.writeheader()
    writer.writerows(keep)
    tmp = path.with_suffix(".csv.tmp")
    tmp.write_text(out.getvalue())
    tmp.replace(path)
    return len(rows) - len(keep)


def _last_version(path: Path) -> int:
    rows = read_rows(path)
    return max((int(r["version"]) for r in rows), default=-1)


class EvalLoop:
    """The evaluator's work, given a server endpoint and (optionally) its stats endpoint."""

    def __init__(self, config: TrainConfig, endpoint: str, stats_endpoint: str | None,
                 run_dir: Path, log: Callable[[str], None] | None = None) -> None:
        if config.eval_every_s <= 0:
            raise ValueError("evaluation is off (eval_every_s = 0)")
        self.config = config
        self.endpoint = endpoint
        self.stats_endpoint = stats_endpoint
        self.path = Path(run_dir) / EVAL_FILE
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.rounds = len({r["version"] for r in read_rows(self.path)})
        self.last_version = _last_version(self.path)
        self.keys: Any = None  # CURVE client keys of a run with --keys
        if config.keys is not None:
            from transport.security import load_client_keys

            self.keys = load_client_keys(config.keys, config.key_name)

    def _counters(self) -> dict[str, Any]:
        if self.stats_endpoint is None:
            return counters_of(None)
        from parameter_server.client import ProtocolError, ServerError, ServerTimeout, read_stats

        try:
            return counters_of(read_stats(self.stats_endpoint,
                                          timeout_s=min(5.0, self.config.timeout_s),
                                          keys=self.keys))
        except (ServerTimeout, ServerError, ProtocolError) as exc:
            self.log(f"evaluator: {exc}; row without counters")
            return counters_of(None)

    def evaluate(self, model: Any, version: int, counters: Mapping[str, Any],
                 final: bool = False) -> list[dict[str, Any]]:
        """Play one round with ``model`` (weights of ``version``) and append its rows."""
        from ..config import eval_games_of
        from ..evaluate import FILTERED_MODES, MODES, evaluate_model

        cfg = self.config
        seed = eval_seed(cfg.seed, self.rounds)
        started = time.monotonic()
        results = [evaluate_model(model, game, cfg.opponent, cfg.eval_games, mode, seed,
                                  layouts=cfg.eval_layouts)
                   for game in eval_games_of(cfg)
                   for mode in MODES + (FILTERED_MODES if cfg.action_filter else ())]
        rows = eval_rows(version, counters, results, seed, time.monotonic() - started, final)
        append_rows(self.path, rows)
        self.rounds += 1
        self.last_version = version
        self.log("evaluator: version {} ".format(version) + ", ".join(
            f"{r['mode']}{'' if r['game'] == rows[0]['game'] else ' ' + r['game']} "
            f"win {r['win_rate']:.0%} suicide {r['suicide_rate']:.0%}" for r in rows) + f" ({rows[0]['eval_s']:.1f} s)")
        return rows

    def run(self, should_stop: Callable[[], bool] = lambda: False,
            max_rounds: int | None = None) -> int:
        """Evaluate every ``eval_every_s`` until ``should_stop()`` (or ``max_rounds``);
        reconnects with backoff when the server stops answering. Returns rounds played."""
        from env import get_config
        from env.features import plane_count
        from parameter_server.client import (ProtocolError, ServerClient, ServerError,
                                             ServerTimeout, reconnect_backoff)

        from ..model import build_model, set_weights

        cfg = self.config
        model = build_model(get_config(cfg.game).board_size, cfg.terminal_prediction,
                            planes=plane_count(cfg.recent_cells), activation=cfg.activation)
        model.eval()
        played, attempt, have = 0, 0, -1
        next_at = time.monotonic()
        client: Any = None
        try:
            while not should_stop() and (max_rounds is None or played < max_rounds):
                if time.monotonic() < next_at:
                    time.sleep(min(0.1, next_at - time.monotonic()))
                    continue
                next_at = time.monotonic() + cfg.eval_every_s
                try:
                    if client is None:
                        client = ServerClient(self.endpoint, EVAL_ROLE, "evaluator",
                                              timeout_s=cfg.timeout_s, keys=self.keys)
                        welcome = client.register({"pid": os.getpid(), "role": EVAL_ROLE})
                        have = -1
                        if welcome.version < self.last_version:
                            dropped = drop_rows_after(self.path, welcome.version)
                            self.log(f"evaluator: the server is at version "
                                     f"{welcome.version}, behind {dropped} rows of "
                                     f"{self.path.name}; dropped them")
                            self.last_version = _last_version(self.path)
                            self.rounds = len({r["version"] for r in read_rows(self.path)})
                    counters = self._counters()
                    reply = client.pull(have)
                    attempt = 0
                except (ServerTimeout, ServerError, ProtocolError) as exc:
                    # As a worker does: a server that is gone, refuses us (ERROR, e.g. at its
                    # worker cap) or sends what we cannot read is tried again after a
                    # backoff, on a new socket, instead of ending the evaluator.
                    if client is not None:
                        client.close()
                    client = None
                    delay = reconnect_backoff(attempt)
                    attempt += 1
                    self.log(f"evaluator: {exc}; trying again in {delay:.2f} s")
                    next_at = time.monotonic() + delay
                    continue
                if reply is None or reply.version <= self.last_version:
                    continue  # nothing new to evaluate
                set_weights(model, reply.weights)
                have = reply.version
                self.evaluate(model, reply.version, counters)
                played += 1
        finally:
            if client is not None:
                client.close()
        return played


def final_evaluation(config: TrainConfig, run_dir: Path,
                     log: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """Evaluate the run's latest checkpoint unless ``eval.csv`` already has its version;
    its rows are marked ``final = 1``. Returns the rows written."""
    import torch

    from parameter_server.checkpoint import load_checkpoint

    from ..model import model_for_weights

    torch.set_num_threads(1)
    ckpt = load_checkpoint(Path(run_dir))
    loop = EvalLoop(config, "", None, run_dir, log)
    if ckpt.version <= loop.last_version:
        return []
    model = model_for_weights(ckpt.weights)
    model.eval()
    return loop.evaluate(model, ckpt.version, counters_of_checkpoint(ckpt.counters),
                         final=True)


def eval_main(config: TrainConfig, endpoint: str, stats_endpoint: str | None, run_dir: str,
              log_path: str | None = None, supervisor_pid: int | None = None) -> None:
    """Entry point of the evaluator OS process: nice itself, one torch thread, evaluate until
    SIGTERM/SIGINT or until the supervisor is gone. A signal ends it at once, mid-round
    included (a round's rows are written in one go, so none are half there)."""
    import torch

    torch.set_num_threads(1)
    if log_path is not None:
        redirect_output(log_path)
    os.nice(config.eval_nice)

    def _exit(signum: int, frame: Any) -> None:
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, _exit)
    signal.signal(signal.SIGINT, _exit)
    loop = EvalLoop(config, endpoint, stats_endpoint, Path(run_dir))
    loop.log(f"evaluator (pid {os.getpid()}, nice +{config.eval_nice}) -> {endpoint}: "
             f"{config.eval_games} games per mode every {config.eval_every_s:g} s vs "
             f"{config.opponent}")
    loop.run(lambda: supervisor_pid is not None and not process_alive(supervisor_pid))


def final_eval_main(config: TrainConfig, run_dir: str, log_path: str | None = None) -> None:
    """Entry point of the process that evaluates a finished run's last checkpoint."""
    if log_path is not None:
        redirect_output(log_path)
    final_evaluation(config, Path(run_dir))
