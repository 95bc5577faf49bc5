"""The parameter server: named float32 tensors, one shared Adam, gradients applied on arrival.

``ParameterServer(initial_weights, bind, stats_bind, run_dir, lr=1e-4, eps=1e-5,
weight_decay=1e-5, max_staleness=None, checkpoint_every_s=300.0, resume=None, ...)``

- Model-agnostic: it holds the tensors named in ``initial_weights`` (names and shapes fixed at
  start; every push must match them) as views into ONE flat float32 vector, with ONE
  ``torch.optim.Adam`` over that vector. Adam is elementwise, so this is the same update as an
  Adam over the separate tensors (with the same shared statistics A3C uses), in one fused
  kernel instead of one per tensor. Once the optimizer has made its first step, each update
  calls that fused kernel directly on the optimizer's own state (bit for bit what
  ``optimizer.step()`` computes, without ~80 us of its Python wrapper per step); checkpoints
  still hold ``optimizer.state_dict()``.
- A push in the server's tensor order is applied from the received frame itself: the gradient
  buffer is handed to the kernel as it arrived (no copy); a push in another order is copied
  into the server's gradient vector first.
- Asynchronous, as A3C: each PUSH is applied when it arrives and bumps ``version`` by one.
  Policy lag = server version - the push's ``base_version``, tracked per worker and role. With
  ``max_staleness`` set, a push whose lag exceeds it is dropped (reason ``"stale"``); a push
  with NaN/Inf or wrong names/shapes is refused (``"non-finite"`` / ``"malformed"``); a push
  based on a version this server never had (it was restarted from an older checkpoint) is
  refused as ``"unknown-version"``. Every refusal is counted in the stats and answered; the
  frames and episodes a refused push reports still count (they were played).
- Replies carry the weights only when the worker's version differs from the server's (and,
  for a push, only when it asked for them: ``want_weights``). The requests that arrived
  together are all applied before their replies are built, so every reply
  carries the newest version (lower policy lag, one snapshot per batch). Replies
  send an immutable snapshot of the weights (one copy per version, shared by all replies at that
  version) with ``copy=False``, so ZeroMQ never reads memory that Adam is changing.
- ROUTER on ``bind`` (workers use DEALER), stats on a separate ROUTER at ``stats_bind``
  (clients use REQ; see ``client.StatsClient``), both polled by one loop that also samples rates,
  writes metrics every ``metrics_every_s`` and checkpoints every ``checkpoint_every_s``.
- Checkpoints (``run_dir/checkpoints``) periodically and on shutdown, also on SIGINT/SIGTERM
  (``serve_forever`` installs handlers when it runs in the main thread), atomic;
  ``resume`` (a file, checkpoint directory or run directory) continues version, weights,
  optimizer state and counters; ``init_from`` (the same kinds of path) starts a new run from
  another run's weights alone (version 0, fresh Adam moments and counters: a curriculum).
  ``uptime_at`` (a server restarted after a crash, from `train`'s supervisor or the Ray
  launcher): the run's training time and the monotonic time it held, carried on to this
  server's start and taken where it exceeds the resumed checkpoint's (`stats.carried_uptime`),
  so that the time axis and a time-decayed learning rate do not step back by what the crash
  lost. Without it, a
  server resumed from its run's own newest checkpoint (a standalone server restarted by
  systemd, or resumed by hand after a kill) begins at its run's last ``metrics.csv`` row where
  that is later (`stats.metrics_time_after`): the training after the checkpoint counts, the
  seconds it was down do not.
- Security (``transport.security``): with ``keys`` both sockets are CURVE servers that
  accept only the client keys in the key folder's allow-list (refused handshakes are counted in
  the snapshot's ``auth`` and ``refused["unknown-key"]``); without keys, binding beyond
  loopback is refused unless ``insecure``. Every frame is capped by ``zmq.MAXMSGSIZE`` (the
  header cap plus the model's size; ZeroMQ drops a larger one before allocating it) and each
  peer's queue by a receive high-water mark. At most ``max_workers`` worker ids are tracked:
  a new id beyond that replaces the one silent longest if it is gone, else it is refused
  (``"too-many-workers"``).
- ``epoch``: random per server process, in every reply; a push of another epoch (computed on
  the weights of a server that has since restarted) is refused as ``"epoch"``, whatever its
  version number says.
- Keys with roles (``transport.security``): the training socket accepts ``worker`` keys only,
  the stats socket ``worker`` and ``stats`` keys. The ZAP handler names the key of every
  message (ZeroMQ's ``User-Id``), and a worker id belongs to the key that first used it:
  another key sending under it is refused (``"worker-id-taken"``), so one client cannot
  write another's records.
- Pushes are idempotent: a PUSH whose ``seq`` is not above the last one handled from its
  worker since that worker's HELLO is refused as ``"duplicate"`` (applied once; its frames
  and episodes counted once). A malformed request makes no worker record (junk with fresh
  ids cannot grow the table past ``max_workers``).
- Housekeeping (rates, metrics, checkpoints, connection counts) never ends the serving loop:
  a failure of any step is logged (rate-limited), counted in the stats' ``errors`` and tried
  again next period. ``close()`` writes the checkpoint first and runs every step on its own,
  then says in one line (``close_failures``) what it could not do.
- Stats snapshots are built on this loop, so they are paced: a request waits for the next
  build, at most every 50 ms and never sooner than 20 times the last build's cost after it;
  one build answers every waiting request (see ``_STATS_COST_RATIO``).
- ``connections`` in the stats: what ZeroMQ refused before any message existed (junk TCP
  connections, failed handshakes, connections dropped for a frame over MAXMSGSIZE), from
  the sockets' monitors (``transport.monitor``).
- ``serve_forever`` runs torch with ``torch_threads`` (default 1) threads: see the comment there.
- ``run_dir/server.json`` names the bound endpoints, the pid, the tensor layout and the options,
  so tools started later (and tests) can find a server bound to a random port.
"""
from __future__ import annotations

import json
import logging
import math
import os
import signal
import socket
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
import zmq

from parameter_server import protocol as P
from parameter_server.checkpoint import (atomic_write_bytes, load_checkpoint, save_checkpoint,
                                         set_aside_newer)
from parameter_server.metrics import MetricsWriter, last_row_time, metrics_row
from parameter_server.schedule import left_of
from transport.monitor import ConnectionCounters
from transport.security import (ANY_ROLE, ServerKeys, ZapHandler, check_bind,
                                listen_securely)
from parameter_server.stats import StatsBook, carried_uptime, finite_only, metrics_time_after
from transport import BindError, EndpointError, bind_socket, check_endpoint, same_address

log = logging.getLogger("parameter_server")
# The fused Adam kernel, called directly by `ParameterServer._step` (None where this torch has
# none); a module attribute so that a test can stand in a kernel that refuses its arguments.
_FUSED_ADAM = getattr(torch, "_fused_adam_", None)

# Messages handled per poll wake-up before housekeeping and the stats socket get a turn.
_BATCH = 64
# Receive queue per peer: a worker has one request outstanding, so a few are plenty.
_ROUTER_RCVHWM = 32
_STATS_RCVHWM = 16
# A STATS_REQUEST is a few bytes; anything near this is not one.
_STATS_MAX_MSG = 64 << 10
# Stats snapshots are built on the loop that applies gradients, and one costs in proportion
# to the worker table (milliseconds for a thousand workers). So requests wait for the next
# build, which comes at most every _STATS_MIN_INTERVAL_S and never sooner than
# _STATS_COST_RATIO times the last build's own cost after it: one build answers every request
# waiting, each reply is still built after its request arrived (a client reads its own
# pushes), and stats pollers at any rate take at most ~1/(1 + ratio) of the loop's time
# (a 1,000-worker table costs ~30 ms to build and encode: one build every ~0.6 s).
_STATS_MIN_INTERVAL_S = 0.05
_STATS_COST_RATIO = 20.0
# Requests waiting for a build, at most (a REQ client has one outstanding; more are dropped
# and counted as "stats-overflow").
_STATS_MAX_WAITING = 1024
# Episode reports kept for episodes.csv between metrics writes (beyond this they are
# dropped and counted: a writer that cannot keep up must not grow the server without end).
_MAX_PENDING_EPISODES = 100_000

DEFAULT_MAX_PUSH_NORM = 1e4
"""Pushes whose gradient L2 norm exceeds this are refused (``norm-too-large``): 250 times the
norm a worker clips to by default (``TrainConfig.max_grad_norm``), and far below the ~1e19 at
which one element's square overflows float32 in Adam's second moment."""


class NonFiniteWeights(RuntimeError):
    """An Adam step left NaN/Inf in the weights: the server stops without serving or saving
    them (the last checkpoint is the state to resume from)."""


Reply = Callable[[], list[Any]]
"""Builds a reply's frames when it is sent (see the handlers)."""


def decayed_lr(lr: float, uptime_s: float, frames: int, decay_s: float | None,
               decay_frames: int | None) -> float:
    """``lr`` falling linearly to 0 over ``decay_s`` seconds of uptime or ``decay_frames``
    env frames, whichever is further along (a horizon of None does not count), then 0
    (pure)."""
    return lr * left_of([(uptime_s, decay_s), (frames, decay_frames)])


def _make_adam(param: torch.nn.Parameter, lr: float, eps: float,
               weight_decay: float) -> torch.optim.Adam:
    """Adam over the flat vector; the fused kernel when this torch has it for CPU."""
    try:
        return torch.optim.Adam([param], lr=lr, eps=eps, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam([param], lr=lr, eps=eps, weight_decay=weight_decay)


def _direct_adam_usable(optimizer: torch.optim.Adam) -> bool:
    """Whether ``torch._fused_adam_`` called by hand computes what ``optimizer.step()`` does:
    one group, the fused kernel chosen, and none of the options that kernel call leaves out."""
    if _FUSED_ADAM is None or len(optimizer.param_groups) != 1:
        return False
    g = optimizer.param_groups[0]
    return (bool(g.get("fused")) and not g.get("amsgrad") and not g.get("maximize")
            and not g.get("capturable") and not g.get("differentiable")
            and not g.get("decoupled_weight_decay", False)
            and all(isinstance(g[k], float) for k in ("lr", "eps", "weight_decay"))
            and all(isinstance(b, float) for b in g["betas"]))


def _relayout(vec: torch.Tensor, src: list[tuple[str, tuple[int, ...]]],
              dst: list[tuple[str, tuple[int, ...]]]) -> torch.Tensor:
    """Reorder a flat vector laid out as ``src`` into the layout ``dst`` (same names/shapes)."""
    offsets, off = {}, 0
    for name, shape in src:
        n = math.prod(shape)
        offsets[name] = (off, n)
        off += n
    parts = [vec[offsets[name][0]:offsets[name][0] + offsets[name][1]] for name, _ in dst]
    return torch.cat(parts) if parts else vec.clone()


def _earlier_init(run_dir: Path) -> tuple[str, int] | None:
    """The ``init_from`` an earlier session of the run in ``run_dir`` recorded in its
    ``server.json``, or None (none recorded, or no readable file)."""
    try:
        options = json.loads((run_dir / "server.json").read_text())["options"]
        if options.get("init_from") is None:
            return None
        return str(options["init_from"]), int(options["init_version"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


class ParameterServer:
    """Holds the global weights and Adam state; serves workers over ZeroMQ (see module doc)."""

    def __init__(self, initial_weights: Mapping[str, np.ndarray], bind: str,
                 stats_bind: str | None = None, run_dir: Path | None = None, lr: float = 1e-4,
                 eps: float = 1e-5, weight_decay: float = 1e-5,
                 max_staleness: int | None = None, checkpoint_every_s: float = 300.0,
                 resume: Path | None = None, metrics_every_s: float = 5.0,
                 keep_checkpoints: int = 3, tensorboard: bool = True,
                 torch_threads: int | None = 1, context: zmq.Context | None = None,
                 keys: "ServerKeys | None" = None, insecure: bool = False,
                 max_workers: int = 1024, alive_after_s: float = 60.0,
                 max_push_norm: float | None = DEFAULT_MAX_PUSH_NORM,
                 lr_decay_s: float | None = None, lr_decay_frames: int | None = None,
                 init_from: Path | None = None,
                 uptime_at: tuple[float, float] | None = None) -> None:
        if not initial_weights:
            raise ValueError("initial_weights is empty")
        for name, horizon in (("lr_decay_s", lr_decay_s), ("lr_decay_frames", lr_decay_frames)):
            if horizon is not None and not (horizon > 0 and math.isfinite(horizon)):
                raise ValueError(f"{name} must be a positive number or None, got {horizon}")
        self.lr_decay_s, self.lr_decay_frames = lr_decay_s, lr_decay_frames
        if max_push_norm is not None and not (max_push_norm > 0 and math.isfinite(
                max_push_norm)):
            raise ValueError(f"max_push_norm must be a positive number or None, got "
                             f"{max_push_norm}")
        self.max_push_norm = max_push_norm
        self._broken: str | None = None
        """Why the weights may no longer be served or saved (see `NonFiniteWeights`)."""
        # Both endpoints are checked before anything is bound (one clear line each).
        check_endpoint(bind, bind=True, what="server endpoint")
        if stats_bind is not None:
            check_endpoint(stats_bind, bind=True, what="stats endpoint")
            if same_address(bind, stats_bind):
                raise EndpointError(f"stats endpoint {stats_bind} is the server endpoint's "
                                    f"address ({bind}); give each its own port")
        check_bind(bind, keys, insecure, "parameter server")
        if stats_bind is not None:
            check_bind(stats_bind, keys, insecure, "stats socket")
        if max_workers < 1:
            raise ValueError("max_workers must be >= 1")
        if max_staleness is not None and max_staleness < 0:
            raise ValueError("max_staleness must be >= 0 or None")
        self.layout: list[tuple[str, tuple[int, ...]]] = []
        for name, value in initial_weights.items():
            arr = np.asarray(value.detach().cpu().numpy() if hasattr(value, "detach") else value)
            self.layout.append((name, tuple(int(d) for d in arr.shape)))
        self.spec = dict(self.layout)
        # The expected layout, built once: a push in this order is checked by one comparison.
        self.wire_layout = P.TensorLayout(self.layout)
        self._names = list(self.wire_layout.names)
        self.num_params = sum(math.prod(s) for _, s in self.layout)
        self.lr, self.eps, self.weight_decay = lr, eps, weight_decay
        self.max_staleness = max_staleness
        self.checkpoint_every_s = checkpoint_every_s
        self.metrics_every_s = metrics_every_s
        self.keep_checkpoints = keep_checkpoints
        self.torch_threads = torch_threads
        self.run_dir = Path(run_dir) if run_dir is not None else None

        # One flat vector; the named tensors are views into it (numpy and torch share memory).
        self._flat = np.zeros(self.num_params, dtype=np.float32)
        self._grad_flat = np.zeros(self.num_params, dtype=np.float32)
        self._views: dict[str, np.ndarray] = {}
        self._grad_views: dict[str, np.ndarray] = {}
        off = 0
        for name, shape in self.layout:
            n = math.prod(shape)
            self._views[name] = self._flat[off:off + n].reshape(shape)
            self._grad_views[name] = self._grad_flat[off:off + n].reshape(shape)
            off += n
        for name, value in initial_weights.items():
            arr = value.detach().cpu().numpy() if hasattr(value, "detach") else value
            np.copyto(self._views[name], np.asarray(arr, dtype=np.float32))
        if not np.isfinite(self._flat).all():
            raise ValueError("initial_weights contain NaN/Inf")
        self._param = torch.nn.Parameter(torch.from_numpy(self._flat))
        # The same memory as a plain tensor, for the direct kernel call (no autograd).
        self._data = torch.from_numpy(self._flat)
        self._grad = torch.from_numpy(self._grad_flat)
        self._param.grad = self._grad
        self.optimizer = _make_adam(self._param, lr, eps, weight_decay)
        self.version = 0
        self.epoch = P.new_epoch()
        self.max_workers = max_workers
        self.stats = StatsBook(alive_after_s=alive_after_s)

        self.init_from: tuple[str, int] | None = None
        """(checkpoint path, its version) whose weights this run started from (`init_from`)."""
        if init_from is not None and resume is None:
            self._init_from(Path(init_from))
        if resume is not None:
            resumed = self._resume(Path(resume))
            if self.run_dir is not None:
                moved = set_aside_newer(self.run_dir / "checkpoints", self.version,
                                        time.strftime("%Y%m%d-%H%M%S"))
                if moved:
                    log.warning("resumed at version %d: %d newer checkpoints of the run "
                                "directory moved to %s (kept, not pruned)", self.version,
                                len(moved), moved[0].parent)
                elif resumed.parent.resolve() == (self.run_dir / "checkpoints").resolve():
                    # The run's own newest checkpoint: a server that died after it (killed,
                    # or restarted by systemd) had trained on, and its last metrics row says
                    # how long; the seconds it was down are not counted (it may have been
                    # down a day).
                    self.stats.uptime_offset = metrics_time_after(
                        self.stats.uptime_offset, self.version,
                        last_row_time(self.run_dir / "metrics.csv"))
        # A server restarted after a crash resumes the uptime its newest checkpoint saved,
        # which misses the training since then; its supervisor, which counted that time
        # (its budget did), hands it over, so that the eval rows' time, the time axis of the
        # curves and a time-decayed learning rate go on where the dead server left them.
        self.stats.uptime_offset = carried_uptime(self.stats.uptime_offset, uptime_at,
                                                  self.stats.started)
        self._direct_adam = _direct_adam_usable(self.optimizer)

        self._snapshot_version = -1
        self._snapshot: P.Packed | None = None
        self._pending_episodes: list[tuple[float, int, str, str, dict[str, Any]]] = []
        self.dropped_episode_rows = 0
        self._stop = threading.Event()
        self._closed = False
        self._last_checkpoint = time.monotonic()
        self._last_metrics = time.monotonic()
        self._last_tick = 0.0
        self.last_checkpoint_path: Path | None = None
        self._stats_waiting: list[list[bytes]] = []
        self._stats_next_build = 0.0
        self.stats_build_s = 0.0
        """What the last stats snapshot cost to build and send (seconds)."""
        self.close_failures: list[str] = []
        """What ``close`` could not do, one line each (empty when it did everything)."""

        self._ctx = context or zmq.Context.instance()
        self._router = self._ctx.socket(zmq.ROUTER)
        self._router.setsockopt(zmq.LINGER, 0)
        # A reply to a worker that has gone is dropped rather than queued forever.
        self._router.setsockopt(zmq.ROUTER_MANDATORY, 0)
        self._router.setsockopt(zmq.MAXMSGSIZE, P.max_message_bytes(self.num_params))
        self._router.setsockopt(zmq.RCVHWM, _ROUTER_RCVHWM)
        self._stats_sock: zmq.Socket | None = None
        self.stats_endpoint: str | None = None
        self._domain = f"pi-a3c-server-{os.getpid()}-{id(self):x}"
        self.auth = listen_securely(self._router, keys, self._domain)
        self.stats_auth = None
        try:
            self.endpoint = bind_socket(self._router, bind, "the server endpoint")
            if stats_bind is not None:
                self._stats_sock = self._ctx.socket(zmq.ROUTER)
                self._stats_sock.setsockopt(zmq.LINGER, 0)
                self._stats_sock.setsockopt(zmq.MAXMSGSIZE, _STATS_MAX_MSG)
                self._stats_sock.setsockopt(zmq.RCVHWM, _STATS_RCVHWM)
                # The stats socket is read-only: a stats key may use it (and only it).
                self.stats_auth = listen_securely(self._stats_sock, keys,
                                                  self._domain + "-stats", ANY_ROLE)
                self.stats_endpoint = bind_socket(self._stats_sock, stats_bind,
                                                  "the stats endpoint")
        except BindError:
            # e.g. the address is in use: leave no half-open server behind.
            self._router.close(linger=0)
            if self._stats_sock is not None:
                self._stats_sock.close(linger=0)
            self._forget_domains()
            raise

        # What ZeroMQ refuses before a message exists (junk connections, failed handshakes,
        # frames above MAXMSGSIZE) is seen only by the sockets' monitors.
        self.connections = ConnectionCounters(self._router, "server")
        self.stats_connections = (ConnectionCounters(self._stats_sock, "stats")
                                  if self._stats_sock is not None else None)

        self.metrics: MetricsWriter | None = None
        if self.run_dir is not None:
            if resume is not None and self.init_from is None:
                # A resumed session of a run that began from another run's weights says so
                # still (the checkpoint holds weights, not where they came from).
                self.init_from = _earlier_init(self.run_dir)
            self.metrics = MetricsWriter(self.run_dir, tensorboard=tensorboard)
            info = {"endpoint": self.endpoint, "stats_endpoint": self.stats_endpoint,
                    "pid": os.getpid(), "num_params": self.num_params, "epoch": self.epoch,
                    "curve": keys is not None,
                    "layout": [[n, list(s)] for n, s in self.layout], "version": self.version,
                    "options": {"lr": lr, "eps": eps, "weight_decay": weight_decay,
                                "lr_decay_s": lr_decay_s, "lr_decay_frames": lr_decay_frames,
                                "max_staleness": max_staleness,
                                "checkpoint_every_s": checkpoint_every_s,
                                "metrics_every_s": metrics_every_s,
                                "resumed_from": str(resume) if resume is not None else None,
                                "init_from": self.init_from[0] if self.init_from else None,
                                "init_version": self.init_from[1] if self.init_from else None},
                    "started_at": time.time(), "host": socket.gethostname(),
                    "stopped_at": None}
            self._info = info
            self._write_info()
            if resume is not None:
                # A row at once: the run's last row is then this line of versions' own, and
                # a later resume never takes the time of rows an older resume abandoned.
                self._guarded("metrics", self.write_metrics)
        log.info("parameter server on %s (stats %s), %d parameters, version %d",
                 self.endpoint, self.stats_endpoint, self.num_params, self.version)

    # -- state ----------------------------------------------------------------------------

    def weights(self) -> dict[str, np.ndarray]:
        """A copy of the current weights."""
        return {name: view.copy() for name, view in self._views.items()}

    def optimizer_state(self) -> dict[str, Any]:
        """The Adam state_dict (over the flat vector laid out as ``self.layout``)."""
        return self.optimizer.state_dict()

    def _init_from(self, path: Path) -> None:
        """Start from another run's weights (a curriculum, a fine-tune): its tensors, with
        this run's version 0, fresh Adam moments and fresh counters. Resuming this run later
        continues from its own checkpoints instead."""
        ckpt = load_checkpoint(path)
        theirs = {name: tuple(int(d) for d in arr.shape) for name, arr in ckpt.weights.items()}
        if theirs != self.spec:
            differ = sorted(n for n in set(theirs) | set(self.spec)
                            if theirs.get(n) != self.spec.get(n))
            raise ValueError(f"init_from checkpoint {ckpt.path} does not fit this run's "
                             f"network: {', '.join(differ[:4])} differ (another board, input "
                             f"planes or head?)")
        for name, arr in ckpt.weights.items():
            if not np.isfinite(arr).all():
                raise ValueError(f"init_from checkpoint {ckpt.path}: {name} holds NaN/Inf")
            np.copyto(self._views[name], arr)
        self.init_from = (str(ckpt.path), int(ckpt.version))
        log.info("weights from %s (version %d); this run starts at version 0", ckpt.path,
                 ckpt.version)

    def _resume(self, path: Path) -> Path:
        """Load the checkpoint ``path`` names into this server; return its file's path."""
        ckpt = load_checkpoint(path)
        if dict(ckpt.optimizer_layout) != self.spec or set(ckpt.weights) != set(self.spec):
            raise ValueError(f"checkpoint {ckpt.path} holds tensors {ckpt.optimizer_layout}, "
                             f"the model has {self.layout}")
        for name, arr in ckpt.weights.items():
            np.copyto(self._views[name], arr)
        state = ckpt.optimizer
        if ckpt.optimizer_layout != self.layout:
            # Same tensors in another order: move the Adam moments with their parameters.
            for entry in state["state"].values():
                for key in ("exp_avg", "exp_avg_sq"):
                    entry[key] = _relayout(entry[key], ckpt.optimizer_layout, self.layout)
        self.optimizer.load_state_dict(state)
        # The state dict brings back the hyperparameters it was saved with (a decayed rate,
        # another --lr): this server's own settings are the ones to go on with.
        self.optimizer.param_groups[0].update(lr=self.lr, eps=self.eps,
                                              weight_decay=self.weight_decay)
        self.version = ckpt.version
        self.stats.load_state(ckpt.counters)
        log.info("resumed from %s at version %d", ckpt.path, self.version)
        return Path(ckpt.path)

    def _weights_snapshot(self) -> P.Packed:
        """Immutable weights at the current version, shared by every reply at this version.

        Replies go out with ``copy=False`` and the next push changes ``_flat`` in place, so
        a reply must never send ``_flat`` itself: ZeroMQ's I/O thread may still be reading it.
        One copy per version (made only when some reply needs the weights) is what it reads.
        """
        if self._snapshot is None or self._snapshot_version != self.version:
            flat = self._flat.copy()
            flat.flags.writeable = False
            self._snapshot, self._snapshot_version = P.Packed(self.wire_layout, flat), self.version
        return self._snapshot

    def _gradient(self, grads: Mapping[str, np.ndarray], flat: np.ndarray | None) -> torch.Tensor:
        """The gradient as one tensor in the server's layout, without a copy when it can be.

        ``flat`` (the received buffer, read-only) is used in place when its tensors are in the
        server's order and the memory it views is writable (a received ZeroMQ frame is; bytes
        are not). The fused kernel only reads the gradient (a test checks the frame's bytes),
        but ``torch.from_numpy`` warns on read-only arrays, so it gets a writable view.
        """
        if flat is not None and flat.size == self.num_params and list(grads) == self._names:
            view = flat.view()
            try:
                view.flags.writeable = True
            except ValueError:
                np.copyto(self._grad_flat, flat)
                return self._grad
            return torch.from_numpy(view)
        for name, grad in grads.items():
            np.copyto(self._grad_views[name], grad)
        return self._grad

    def current_lr(self) -> float:
        """The learning rate of the next step: ``lr``, or its linear decay (`decayed_lr`)
        by the server's total uptime and frames."""
        if self.lr_decay_s is None and self.lr_decay_frames is None:
            return self.lr
        return decayed_lr(self.lr, *self._trained(), self.lr_decay_s, self.lr_decay_frames)

    def _step(self, grad: torch.Tensor) -> None:
        """One Adam step of the flat vector with gradient ``grad`` (see the module doc)."""
        self.optimizer.param_groups[0]["lr"] = self.current_lr()
        state = self.optimizer.state.get(self._param)
        if not self._direct_adam or not state:
            # The first step creates Adam's state the torch way; the kernel call needs it.
            self._param.grad = grad
            try:
                self.optimizer.step()
            finally:
                self._param.grad = self._grad
            return
        g = self.optimizer.param_groups[0]
        step = state["step"]
        step += 1  # what torch's _fused_adam does (_foreach_add_) before the kernel
        try:
            _FUSED_ADAM([self._data], [grad], [state["exp_avg"]], [state["exp_avg_sq"]],
                               [], [step], amsgrad=False, lr=g["lr"], beta1=g["betas"][0],
                               beta2=g["betas"][1], weight_decay=g["weight_decay"],
                               eps=g["eps"], maximize=False)
        except (TypeError, RuntimeError) as exc:
            # A private op: another torch release may call it differently. Its arguments are
            # checked before any work, so undo the step count and go the public way for good.
            step -= 1
            log.warning("direct fused Adam call failed (%s); using optimizer.step()", exc)
            self._direct_adam = False
            self._step(grad)

    def _apply(self, grads: Mapping[str, np.ndarray], flat: np.ndarray | None = None) -> None:
        """Apply one gradient (named arrays; ``flat`` the same as one received vector), then
        check the weights are still finite (one sum: NaN/Inf propagate through it)."""
        self._step(self._gradient(grads, flat))
        self.version += 1
        if not math.isfinite(float(self._data.sum())):
            self._broken = (f"the weights became non-finite at version {self.version} (the "
                            f"last checkpoint, {self.last_checkpoint_path}, is the last good "
                            f"state; resume from it)")
            raise NonFiniteWeights(self._broken)

    # -- request handlers (one per kind) --------------------------------------------------

    # Each handler updates the state at once and returns a Reply: a function that builds the
    # reply frames when it is sent. The loop sends the replies of a batch after the whole batch
    # is applied, so each is built from the newest version, from one weights snapshot.

    def _trained(self) -> P.Trained:
        """How far the run has trained, for the replies that carry weights: the clocks of
        the learning rate's decay (`current_lr`) and of the workers' schedules."""
        return self.stats.uptime() + self.stats.uptime_offset, self.stats.frames

    def _weights_reply(self, seq: int, kind: bytes = P.WEIGHTS) -> Reply:
        return lambda: P.encode_weights(seq, self.version, self._weights_snapshot(), kind,
                                        self.epoch, self._trained())

    def _on_hello(self, req: P.Hello) -> Reply:
        rec = self.stats.seen(req.role, req.worker_id, req.meta)
        rec.last_push_seq = None  # a new client (or a restarted one) numbers from 1 again
        log.info("worker %s (%s) registered", req.worker_id, req.role)
        return self._weights_reply(req.seq, P.WELCOME)

    def _on_push(self, req: P.Push) -> Reply:
        rec = self.stats.workers.get(req.worker_id)
        if rec is not None and rec.last_push_seq is not None and req.seq <= rec.last_push_seq:
            # Sent again (a retry, a replay, a client bug): applied once only, and its frames
            # and episodes were counted the first time.
            self.stats.refuse_push(req.worker_id, "duplicate")
            self._log_refusal("duplicate", f"push seq {req.seq} from {req.worker_id} after "
                                           f"seq {rec.last_push_seq}")
            return lambda: P.encode_push_reply(req.seq, False, "duplicate", self.version, None,
                                               self.epoch, self._trained())
        lag = self.version - req.base_version
        reason: str | None = None
        other_epoch = req.epoch != self.epoch
        if other_epoch:
            # Computed on another server lifetime's weights: its version means nothing here.
            reason, lag = "epoch", 0
        elif lag < 0:
            reason = "unknown-version"
        elif self.max_staleness is not None and lag > self.max_staleness:
            reason = "stale"
        elif self.max_push_norm is not None and not req.norm <= self.max_push_norm:
            # Finite but huge: one such step would make Adam's second moment inf (or huge),
            # so that no later update moves the weights.
            reason = "norm-too-large"
            self._log_refusal(reason, f"gradient norm {req.norm:.3g} from {req.worker_id} "
                                      f"exceeds the cap {self.max_push_norm:g}")
        if reason is None:
            self._apply(req.grads, req.flat)
        self.stats.record_push(req.role, req.worker_id, max(lag, 0), reason is None, reason)
        self.stats.workers[req.worker_id].last_push_seq = req.seq
        self._record_episodes(req.role, req.worker_id, req.frames, req.episodes)

        def reply() -> list[Any]:
            weights = (self._weights_snapshot() if req.want_weights and (
                other_epoch or req.base_version != self.version) else None)
            return P.encode_push_reply(req.seq, reason is None, reason, self.version, weights,
                                       self.epoch, self._trained())
        return reply

    def _on_pull(self, req: P.Pull) -> Reply:
        self.stats.seen(req.role, req.worker_id)

        def reply() -> list[Any]:
            if req.have_version == self.version and req.epoch == self.epoch:
                return P.encode_up_to_date(req.seq, self.version, self.epoch)
            return P.encode_weights(req.seq, self.version, self._weights_snapshot(),
                                    epoch=self.epoch, trained=self._trained())
        return reply

    def _on_heartbeat(self, req: P.Heartbeat) -> Reply:
        self.stats.seen(req.role, req.worker_id)
        return lambda: P.encode_ack(req.seq, self.version, self.epoch)

    def _on_report(self, req: P.Report) -> Reply:
        self._record_episodes(req.role, req.worker_id, req.frames, req.episodes)
        return lambda: P.encode_ack(req.seq, self.version, self.epoch)

    def _record_episodes(self, role: str, worker_id: str, frames: int,
                         episodes: list[dict[str, Any]]) -> None:
        self.stats.record_frames(role, worker_id, frames)
        if episodes:
            self.stats.record_episodes(role, worker_id, episodes)
            if self.metrics is None:
                return  # no episodes.csv to write them to
            room = _MAX_PENDING_EPISODES - len(self._pending_episodes)
            if room < len(episodes):
                self.dropped_episode_rows += len(episodes) - max(room, 0)
                self.stats.error("episode-rows-dropped")
                episodes = episodes[:max(room, 0)]
            now = time.time()
            self._pending_episodes.extend((now, self.version, role, worker_id, ep)
                                          for ep in episodes)

    def _log_refusal(self, reason: str, text: str) -> None:
        count = self.stats.refused.get(reason, 0) + 1
        if count <= 10 or count % 1000 == 0:  # a misbehaving worker must not flood the log
            log.warning("refused a push (%s, %d so far): %s", reason, count, text)

    def _on_bad_request(self, exc: P.ProtocolError) -> Reply:
        reason = "non-finite" if "non-finite" in exc.reason else "malformed"
        if exc.worker_id is not None and exc.kind == P.PUSH:
            self.stats.refuse_push(exc.worker_id, reason)
        else:
            self.stats.refuse(reason)
        count = self.stats.refused.get(reason, 0)
        if count <= 10 or count % 1000 == 0:  # a misbehaving worker must not flood the log
            log.warning("refused a request (%s, %d so far): %s", reason, count, exc.reason)
        seq = exc.seq if exc.seq is not None else -1
        if exc.kind == P.PUSH and exc.seq is not None:
            text = f"{reason}: {exc.reason}"
            return lambda: P.encode_push_reply(seq, False, text, self.version, None,
                                               self.epoch, self._trained())
        return lambda: P.encode_error(seq, exc.reason)

    _HANDLERS = {P.Hello: _on_hello, P.Push: _on_push, P.Pull: _on_pull,
                 P.Heartbeat: _on_heartbeat, P.Report: _on_report}

    def _dispatch(self, frames: list[Any], key: str | None = None) -> Reply:
        try:
            req = P.decode_request(frames, self.wire_layout)
        except P.ProtocolError as exc:
            return self._on_bad_request(exc)
        rec = self.stats.workers.get(req.worker_id)
        if key is not None and rec is not None and rec.key not in (None, key):
            # A worker id belongs to the key that first used it: one client cannot write
            # (or refresh) another's records.
            self.stats.refuse("worker-id-taken")
            self._log_refusal("worker-id-taken", f"key {key!r} used worker id "
                                                 f"{req.worker_id!r} of key {rec.key!r}")
            text = f"worker id {req.worker_id!r} belongs to another client key"
            if isinstance(req, P.Push):
                return lambda: P.encode_push_reply(req.seq, False, "worker-id-taken",
                                                   self.version, None, self.epoch,
                                                   self._trained())
            return lambda: P.encode_error(req.seq, text)
        if req.worker_id not in self.stats.workers and not self.stats.make_room(
                self.max_workers):
            self.stats.refuse("too-many-workers")
            text = (f"the server tracks at most {self.max_workers} workers and none of them "
                    f"is gone; worker {req.worker_id!r} is refused")
            if isinstance(req, P.Push):
                return lambda: P.encode_push_reply(req.seq, False, "too-many-workers",
                                                   self.version, None, self.epoch,
                                                   self._trained())
            return lambda: P.encode_error(req.seq, text)
        try:
            build = self._HANDLERS[type(req)](self, req)
            if key is not None and (mine := self.stats.workers.get(req.worker_id)):
                mine.key = key
        except NonFiniteWeights:
            raise  # nothing more may be served or saved: serve_forever stops the server
        except Exception as exc:  # a bug must cost one request, not the whole training run
            return self._internal_error(req, exc)

        def reply() -> list[Any]:
            # Built later, when the batch is sent: a failure there costs this request only.
            try:
                return build()
            except Exception as exc:
                return self._internal_error(req, exc)()
        return reply

    def _internal_error(self, req: P.Request, exc: Exception) -> Reply:
        log.exception("internal error on %s from %s", type(req).__name__, req.worker_id)
        self.stats.refuse("internal-error")
        reason = f"internal error: {type(exc).__name__}: {exc}"
        return lambda: P.encode_error(req.seq, reason)

    def handle(self, frames: list[Any]) -> list[Any]:
        """Decode one request (without the ROUTER identity), act on it, return the reply."""
        return self._dispatch(frames)()

    # -- loop -----------------------------------------------------------------------------

    def _serve_router(self) -> None:
        pending: list[tuple[Any, Reply]] = []
        for _ in range(_BATCH):
            try:
                msg = self._router.recv_multipart(flags=zmq.NOBLOCK, copy=False)
            except zmq.Again:
                break
            if len(msg) < 2:
                self.stats.refuse("malformed")
                continue
            # With keys, ZeroMQ names the CURVE key that sent the message (the ZAP
            # handler's User-Id); without keys there is no key to bind a worker id to.
            key = msg[1].get("User-Id") if self.auth is not None else None
            pending.append((msg[0], self._dispatch(msg[1:], key or None)))
        for identity, reply in pending:
            self._router.send_multipart([identity, *reply()], copy=False)

    def _serve_stats(self) -> None:
        """Read stats requests; a malformed one is answered at once, a valid one waits for
        the next snapshot build (see ``_STATS_COST_RATIO``)."""
        assert self._stats_sock is not None
        for _ in range(_BATCH):
            try:
                msg = self._stats_sock.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            # REQ clients put an empty delimiter between their identity and the message;
            # without one there is no envelope to answer behind: counted, not answered.
            if b"" not in msg:
                self.stats.refuse("malformed-stats")
                continue
            split = msg.index(b"")
            envelope, body = msg[:split + 1], msg[split + 1:]
            try:
                P.decode_stats_request(body)
            except P.ProtocolError as exc:
                self.stats.refuse("malformed-stats")
                self._stats_sock.send_multipart(
                    [*envelope, *P.encode_stats_reply({"error": exc.reason})])
                continue
            if len(self._stats_waiting) >= _STATS_MAX_WAITING:
                self._stats_waiting.pop(0)
                self.stats.refuse("stats-overflow")
            self._stats_waiting.append(envelope)

    def _answer_stats(self) -> None:
        """Build one snapshot for every waiting stats request when the pace allows."""
        if not self._stats_waiting or time.monotonic() < self._stats_next_build:
            return
        started = time.perf_counter()
        try:
            reply = P.encode_stats_reply(self.snapshot())
        except Exception as exc:  # a snapshot that is not strict JSON, or a bug
            self._note_failure("stats-snapshot", exc)
            reply = P.encode_stats_reply({"error": f"snapshot failed: {exc}"})
        waiting, self._stats_waiting = self._stats_waiting, []
        assert self._stats_sock is not None
        for envelope in waiting:
            self._stats_sock.send_multipart([*envelope, *reply])
        cost = time.perf_counter() - started
        self.stats_build_s = cost
        self._stats_next_build = time.monotonic() + max(_STATS_MIN_INTERVAL_S,
                                                        _STATS_COST_RATIO * cost)

    def snapshot(self) -> dict[str, Any]:
        """The live stats (what the stats socket serves and metrics.csv records); strict JSON
        always: a non-finite value (which validated reports cannot make) becomes null and is
        counted as the error ``non-finite-stats``."""
        snap = self._raw_snapshot()
        snap, bad = finite_only(snap)
        if bad:
            self.stats.error("non-finite-stats")
            log.error("%d non-finite values in the stats snapshot, served as null", bad)
            snap["errors"] = dict(self.stats.errors)
        return snap

    def _raw_snapshot(self) -> dict[str, Any]:
        snap = self.stats.snapshot(self.version)
        snap["epoch"] = self.epoch
        snap["connections"] = self.connections.as_dict()
        if self.stats_connections is not None:
            snap["connections"]["stats"] = self.stats_connections.as_dict()
        if self.auth is not None:
            snap["auth"] = self.auth.as_dict()
            if self.stats_auth is not None:
                snap["auth"]["stats"] = self.stats_auth.as_dict()
            refused = self.auth.refused + (self.stats_auth.refused if self.stats_auth else 0)
            if refused:
                snap["refused"]["unknown-key"] = refused
                snap["refused_total"] += refused
        snap["server"] = {"endpoint": self.endpoint, "stats_endpoint": self.stats_endpoint,
                          "pid": os.getpid(), "num_params": self.num_params, "lr": self.lr,
                          "lr_now": self.current_lr(), "lr_decay_s": self.lr_decay_s,
                          "lr_decay_frames": self.lr_decay_frames,
                          "eps": self.eps, "weight_decay": self.weight_decay,
                          "max_staleness": self.max_staleness,
                          "max_push_norm": self.max_push_norm,
                          "run_dir": str(self.run_dir) if self.run_dir else None}
        return snap

    def _housekeeping(self) -> None:
        now = time.monotonic()
        if now - self._last_tick >= 0.25:
            self._last_tick = now
            self._guarded("stats", self.stats.tick)
        # No failure of the server's own bookkeeping (a full disk, an unwritable file, a bug)
        # may end a training run: each is logged, counted, and tried again next period.
        if self.metrics is not None and now - self._last_metrics >= self.metrics_every_s:
            self._last_metrics = now
            self._guarded("metrics", self.write_metrics)
        if (self.run_dir is not None and self.checkpoint_every_s > 0
                and now - self._last_checkpoint >= self.checkpoint_every_s):
            self._last_checkpoint = now
            self._guarded("checkpoint", self.checkpoint)

    def _guarded(self, what: str, work: Callable[[], Any]) -> str | None:
        """Run one piece of housekeeping; an exception is logged (the first few and then
        every 100th of a kind, with its traceback), counted as the error ``what`` and
        returned as one line instead of ending the serving loop."""
        try:
            work()
            return None
        except Exception as exc:
            return self._note_failure(what, exc)

    def _note_failure(self, what: str, exc: Exception) -> str:
        """Count and log (rate-limited) a failure of the server's own work; one line."""
        self.stats.error(what)
        count = self.stats.errors[what]
        if count <= 3 or count % 100 == 0:
            log.error("%s failed (%d so far)", what, count, exc_info=exc)
        return f"{what} ({type(exc).__name__}: {str(exc)[:200]})"

    def write_metrics(self) -> None:
        """Append a metrics row and the pending episodes to the run directory (the metrics
        row first: an unwritable episodes.csv must not stop metrics.csv)."""
        self._last_metrics = time.monotonic()
        if self.metrics is None:
            return
        self.metrics.write(metrics_row(self.snapshot()))
        self.metrics.write_episodes(self._pending_episodes)
        self._pending_episodes = []

    def checkpoint(self) -> Path | None:
        """Write a checkpoint now (atomically); None without a run directory, or when the
        weights are broken (non-finite: the last checkpoint stays the newest)."""
        self._last_checkpoint = time.monotonic()
        if self.run_dir is None or self._broken is not None:
            return None
        path = save_checkpoint(self.run_dir / "checkpoints", self.version, self._views,
                               self.optimizer.state_dict(), self.layout, self.stats.to_state(),
                               time.time(), keep=self.keep_checkpoints)
        self.last_checkpoint_path = path
        self.stats.checkpoint = {"path": str(path), "version": self.version,
                                 "time": time.time()}
        log.info("checkpoint %s", path)
        return path

    def stop(self) -> None:
        """Ask ``serve_forever`` to return (safe from another thread or a signal handler)."""
        self._stop.set()

    def serve_forever(self, stop_event: Any = None, duration_s: float | None = None) -> None:
        """Serve until ``stop_event.is_set()``, ``stop()``, SIGINT/SIGTERM or ``duration_s``."""
        previous: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, lambda *_: self._stop.set())
        poller = zmq.Poller()
        poller.register(self._router, zmq.POLLIN)
        if self._stats_sock is not None:
            poller.register(self._stats_sock, zmq.POLLIN)
        deadline = None if duration_s is None else time.monotonic() + duration_s
        # One Adam step on ~300k floats is well under a millisecond on one core; torch's
        # default of a thread per core makes it 10-50x slower whenever the cores are busy
        # (spin-waiting threads), which they are when workers share the machine.
        threads_before = torch.get_num_threads()
        if self.torch_threads:
            torch.set_num_threads(self.torch_threads)
        try:
            while not self._stop.is_set():
                if stop_event is not None and stop_event.is_set():
                    break
                if deadline is not None and time.monotonic() >= deadline:
                    break
                timeout_ms = 100
                if self._stats_waiting:  # wake for the next stats build
                    timeout_ms = max(0, min(timeout_ms, math.ceil(
                        1000 * (self._stats_next_build - time.monotonic()))))
                events = dict(poller.poll(timeout=timeout_ms))
                if self._router in events:
                    self._serve_router()
                if self._stats_sock is not None and self._stats_sock in events:
                    self._serve_stats()
                if self._stats_waiting:
                    self._answer_stats()
                self._housekeeping()
        finally:
            torch.set_num_threads(threads_before)
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def run(self, duration_s: float | None = None, stop_event: Any = None) -> dict[str, Any]:
        """Serve (for ``duration_s`` or until stopped), then close; returns the final stats."""
        try:
            self.serve_forever(stop_event=stop_event, duration_s=duration_s)
        finally:
            snap = self.snapshot()
            self.close()
        return snap

    def _write_info(self) -> None:
        assert self.run_dir is not None
        atomic_write_bytes(self.run_dir / "server.json",
                           json.dumps(self._info, indent=2).encode("utf-8"))

    def close(self) -> None:
        """Final metrics and checkpoint (with a run directory), then close the sockets and
        mark ``server.json`` stopped (so ``pi-a3c stats`` says the server is gone)."""
        if self._closed:
            return
        self._closed = True
        # The checkpoint comes first and every step stands on its own: an unwritable
        # episodes.csv (or any failure of one step) must not cost the updates since the last
        # periodic checkpoint, nor leave the sockets open.
        steps: list[tuple[str, Callable[[], Any]]] = []
        if self.run_dir is not None:
            steps += [("checkpoint", self.checkpoint), ("metrics", self.write_metrics)]
        if self.metrics is not None:
            steps.append(("metrics-close", self.metrics.close))
        steps += [("monitor-close", self._close_monitors),
                  ("router-close", lambda: self._router.close(linger=0)),
                  ("stats-close", lambda: self._stats_sock is not None
                   and self._stats_sock.close(linger=0)),
                  ("auth-close", self._forget_domains)]
        if self.run_dir is not None:
            steps.append(("server.json", self._mark_stopped))
        failed = [line for what, work in steps if (line := self._guarded(what, work))]
        self.close_failures = failed
        if failed:
            log.error("on close, could not finish: %s", "; ".join(failed))

    def _mark_stopped(self) -> None:
        self._info.update(stopped_at=time.time(), version=self.version)
        self._write_info()

    def _close_monitors(self) -> None:
        self.connections.close(self._router)
        if self.stats_connections is not None:
            self.stats_connections.close(self._stats_sock)

    def _forget_domains(self) -> None:
        if self.auth is not None:
            handler = ZapHandler.for_context(self._ctx)
            handler.unregister(self._domain)
            handler.unregister(self._domain + "-stats")

    def __enter__(self) -> "ParameterServer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
