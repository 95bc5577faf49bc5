"""Training statistics kept by the server, per worker and per role, and the live JSON snapshot.

Roles stay apart on purpose: the paper's learning curves use only the A3C workers' episodes
(demonstrators act with the planner, so their win rate says nothing about the policy).

Snapshot layout (``StatsBook.snapshot``)::

    {"time", "uptime_s", "version", "updates", "updates_per_s", "frames", "frames_per_s",
     "episodes", "refused": {reason: count}, "errors": {what: count},
     "checkpoint": {...} | None,
     "roles":   {role: {workers, episodes, wins, ties, losses, win_rate, tie_rate, loss_rate,
                        suicides, suicide_rate, suicides_blast, suicide_blast_rate,
                        mean_reward, mean_length, recent: {...},
                        frames, pushes, accepted, refused, mean_lag, max_lag,
                        alive_workers}},
     "workers": {worker_id: {role, episodes, ..., last_lag, mean_lag, max_lag, last_seen_s,
                             last_seen, alive, meta}}}

A worker is ``alive`` while it was heard from (any request, heartbeats included) within
``alive_after_s``; a resumed server keeps the checkpoint's workers with their last-seen times.

Rates are measured over the last ``window_s`` seconds (``RateMeter``); ``*_mean`` variants over
the whole uptime.
"""
from __future__ import annotations

import json
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping

RECENT_EPISODES = 100
LAG_BUCKETS = 24
"""Policy-lag histogram buckets per role: 0, 1, 2-3, 4-7, ... (powers of two), the last
holding every lag from 2**22 up."""


def lag_bucket_label(index: int) -> str:
    """``0``, ``1``, ``2-3``, ``4-7``, ..., and ``>=4194304`` for the last bucket."""
    if index == 0:
        return "0"
    low = 1 << (index - 1)
    if index == LAG_BUCKETS - 1:
        return f">={low}"
    return str(low) if index == 1 else f"{low}-{2 * low - 1}"


class RateMeter:
    """Events per second over a sliding window, from cumulative totals sampled now and then."""

    def __init__(self, window_s: float = 10.0) -> None:
        self.window_s = window_s
        self._samples: deque[tuple[float, float]] = deque()

    def sample(self, now: float, total: float) -> None:
        """Record the cumulative ``total`` at time ``now`` (monotonic seconds)."""
        self._samples.append((now, total))
        # Keep one sample older than the window so the rate spans the whole window.
        while len(self._samples) > 2 and self._samples[1][0] < now - self.window_s:
            self._samples.popleft()

    def rate(self) -> float:
        """Events per second between the oldest and newest sample kept (0 with < 2 samples)."""
        if len(self._samples) < 2:
            return 0.0
        (t0, n0), (t1, n1) = self._samples[0], self._samples[-1]
        return (n1 - n0) / (t1 - t0) if t1 > t0 else 0.0


@dataclass
class Tally:
    """Counters shared by one worker and by a whole role."""

    episodes: int = 0
    wins: int = 0
    ties: int = 0
    losses: int = 0
    suicides: int = 0
    suicides_blast: int = 0
    reward_sum: float = 0.0
    length_sum: int = 0
    frames: int = 0
    pushes: int = 0
    accepted: int = 0
    refused: int = 0
    lag_sum: int = 0
    lag_count: int = 0
    max_lag: int = 0
    recent: deque = field(default_factory=lambda: deque(maxlen=RECENT_EPISODES))

    def add_episode(self, ep: Mapping[str, Any]) -> None:
        self.episodes += 1
        result = ep["result"]
        if result == "win":
            self.wins += 1
        elif result == "tie":
            self.ties += 1
        else:
            self.losses += 1
        self.suicides += bool(ep["suicide"])
        self.suicides_blast += bool(ep.get("suicide_blast", False))
        self.reward_sum += float(ep["reward"])
        self.length_sum += int(ep["length"])
        self.recent.append((result, bool(ep["suicide"]), float(ep["reward"]), int(ep["length"]),
                            bool(ep.get("suicide_blast", False))))

    def add_push(self, lag: int, accepted: bool) -> None:
        self.pushes += 1
        self.lag_sum += lag
        self.lag_count += 1
        self.max_lag = max(self.max_lag, lag)
        if accepted:
            self.accepted += 1
        else:
            self.refused += 1

    def summary(self) -> dict[str, Any]:
        n = self.episodes
        return {
            "episodes": n, "wins": self.wins, "ties": self.ties, "losses": self.losses,
            "win_rate": self.wins / n if n else None,
            "tie_rate": self.ties / n if n else None,
            "loss_rate": self.losses / n if n else None,
            "suicides": self.suicides, "suicide_rate": self.suicides / n if n else None,
            "suicides_blast": self.suicides_blast,
            "suicide_blast_rate": self.suicides_blast / n if n else None,
            "mean_reward": self.reward_sum / n if n else None,
            "mean_length": self.length_sum / n if n else None,
            "recent": _recent_summary(self.recent),
            "frames": self.frames, "pushes": self.pushes, "accepted": self.accepted,
            "refused": self.refused,
            "mean_lag": self.lag_sum / self.lag_count if self.lag_count else None,
            "max_lag": self.max_lag,
        }

    def to_state(self) -> dict[str, Any]:
        """Plain counters for a checkpoint."""
        state = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "recent"}
        state["recent"] = [list(e) for e in self.recent]
        return state

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> "Tally":
        tally = cls(**{k: v for k, v in state.items() if k != "recent"})
        # Checkpoints from before suicide_blast hold 4-field entries: that count is unknown
        # there, so False.
        tally.recent.extend(tuple(e) + (False,) * (5 - len(e)) for e in state.get("recent", []))
        return tally


def _jsonable(meta: Mapping[str, Any]) -> dict[str, Any]:
    """A worker's HELLO meta as strict JSON (bytes become text; NaN is refused), so one odd
    value from a worker can never break the stats snapshot."""
    try:
        return json.loads(json.dumps(dict(meta), default=str, allow_nan=False))
    except (TypeError, ValueError) as exc:
        return {"unreadable": str(exc)}


def finite_only(value: Any) -> tuple[Any, int]:
    """``value`` (nested dicts and lists) with every NaN/Inf float replaced by None, and how
    many were replaced: a snapshot must stay strict JSON whatever the counters hold."""
    if isinstance(value, float):
        return (value, 0) if math.isfinite(value) else (None, 1)
    if isinstance(value, dict):
        out, bad = {}, 0
        for k, v in value.items():
            out[k], n = finite_only(v)
            bad += n
        return out, bad
    if isinstance(value, (list, tuple)):
        items = [finite_only(v) for v in value]
        return [v for v, _ in items], sum(n for _, n in items)
    return value, 0


def _recent_summary(recent: Iterable[tuple[str, bool, float, int, bool]]) -> dict[str, Any]:
    items = list(recent)
    n = len(items)
    if not n:
        return {"episodes": 0, "win_rate": None, "suicide_rate": None,
                "suicide_blast_rate": None, "mean_reward": None, "mean_length": None}
    return {
        "episodes": n,
        "win_rate": sum(r == "win" for r, *_ in items) / n,
        "suicide_rate": sum(item[1] for item in items) / n,
        "suicide_blast_rate": sum(item[4] for item in items) / n,
        "mean_reward": sum(item[2] for item in items) / n,
        "mean_length": sum(item[3] for item in items) / n,
    }


@dataclass
class WorkerRecord:
    """What the server knows of one worker."""

    role: str
    tally: Tally = field(default_factory=Tally)
    last_lag: int | None = None
    first_seen: float = 0.0
    last_seen: float = 0.0
    meta: dict[str, Any] = field(default_factory=dict)
    last_push_seq: int | None = None
    """The ``seq`` of the last PUSH handled from this worker since its HELLO (a client numbers
    its requests upwards, so a PUSH at or below it is a duplicate). Not checkpointed: pushes
    made before a restart are refused by their epoch."""
    key: str | None = None
    """The CURVE client key (its name in the key folder) that first used this worker id; the
    id is refused to every other key (None on a server without keys)."""


def carried_uptime(checkpointed_s: float, uptime_at: tuple[float, float] | None,
                   started: float) -> float:
    """The training time a (re)started server's clock begins at: its checkpoint's
    (``checkpointed_s``), or, where more, the run's time ``uptime_at`` = (seconds, the
    monotonic time they held, one clock for every process of the machine) carried on to
    ``started``, the monotonic time the server's own clock starts. A crash restart needs the
    latter: the checkpoint misses the training since it, and the time to restart counts as
    the run's budget counts it. A non-finite reading is ignored."""
    if uptime_at is None:
        return checkpointed_s
    seconds, at = (float(x) for x in uptime_at)
    if not (math.isfinite(seconds) and math.isfinite(at)):
        return checkpointed_s
    return max(checkpointed_s, seconds + started - at)


def metrics_time_after(checkpointed_s: float, version: int,
                       last_row: tuple[int, float] | None) -> float:
    """The training time a server resumed from its run's newest checkpoint (at ``version``,
    ``checkpointed_s`` seconds) begins at, given the run's last metrics row (``version``,
    ``total_uptime_s``; `metrics.last_row_time`): the row's time where it was written at or
    after the checkpoint and is later. A row of a lower version was written before the
    checkpoint, or by an abandoned line of versions, and says nothing of this one."""
    if last_row is None:
        return checkpointed_s
    row_version, seconds = last_row
    if row_version < version or not math.isfinite(seconds):
        return checkpointed_s
    return max(checkpointed_s, seconds)


class StatsBook:
    """Per-worker and per-role counters plus server totals; produces the JSON snapshot.

    ``clock`` is wall time (for "last seen"); ``monotonic`` drives uptime and rates. Both are
    injectable so tests can drive time by hand.
    """

    def __init__(self, clock: Callable[[], float] = time.time,
                 monotonic: Callable[[], float] = time.monotonic, window_s: float = 10.0,
                 alive_after_s: float = 60.0) -> None:
        self.clock = clock
        self.alive_after_s = alive_after_s  # a worker silent for longer is shown as gone
        self.monotonic = monotonic
        self.started = monotonic()
        self.started_wall = clock()
        self.workers: dict[str, WorkerRecord] = {}
        self.roles: dict[str, Tally] = {}
        self.refused: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self.updates = 0
        self.frames = 0
        self.episodes = 0
        self.update_rate = RateMeter(window_s)
        self.frame_rate = RateMeter(window_s)
        self.checkpoint: dict[str, Any] | None = None
        self.lag_hist: dict[str, list[int]] = {}
        """Per role, pushes by policy lag (``LAG_BUCKETS`` power-of-two buckets)."""
        self.forgotten_workers = 0  # records dropped to make room for new worker ids
        self.uptime_offset = 0.0  # uptime carried over from a resumed checkpoint
        # Totals at start (non-zero after a resume), so mean rates cover this run only.
        self._updates_at_start = 0
        self._frames_at_start = 0

    def seen(self, role: str, worker_id: str, meta: Mapping[str, Any] | None = None
             ) -> WorkerRecord:
        """Touch (or create) a worker's record; a worker that changes role is re-filed."""
        now = self.clock()
        rec = self.workers.get(worker_id)
        if rec is None or rec.role != role:
            rec = WorkerRecord(role=role, first_seen=now)
            self.workers[worker_id] = rec
        rec.last_seen = now
        if meta:
            rec.meta = _jsonable(meta)
        if role not in self.roles:  # not setdefault: that builds a Tally on every push
            self.roles[role] = Tally()
        return rec

    def make_room(self, max_workers: int) -> bool:
        """Whether a new worker id may get a record: yes below ``max_workers``; at the cap,
        the worker silent longest is forgotten if it is gone (its role's totals stay),
        else no."""
        if len(self.workers) < max_workers:
            return True
        wid, rec = min(self.workers.items(), key=lambda item: item[1].last_seen)
        if self.clock() - rec.last_seen <= self.alive_after_s:
            return False
        del self.workers[wid]
        self.forgotten_workers += 1
        return True

    def record_push(self, role: str, worker_id: str, lag: int, accepted: bool,
                    reason: str | None = None) -> None:
        """One push and its policy lag (server version - the push's base version)."""
        rec = self.seen(role, worker_id)
        rec.last_lag = lag
        rec.tally.add_push(lag, accepted)
        self.roles[role].add_push(lag, accepted)
        hist = self.lag_hist.get(role)
        if hist is None:
            hist = self.lag_hist[role] = [0] * LAG_BUCKETS
        hist[min(lag.bit_length(), LAG_BUCKETS - 1)] += 1
        if accepted:
            self.updates += 1
        else:
            self.refuse(reason or "unknown")

    def refuse_push(self, worker_id: str, reason: str) -> None:
        """A push refused before it was understood (malformed, non-finite, a duplicate): it
        counts against its worker only when that worker already has a record, so that junk
        with ever-new ids cannot grow the table (records are made by validated messages)."""
        rec = self.workers.get(worker_id)
        if rec is not None:
            rec.tally.add_push(0, False)
            self.roles[rec.role].add_push(0, False)
        self.refuse(reason)

    def refuse(self, reason: str) -> None:
        """Count a refused message by reason (``stale``, ``non-finite``, ``malformed``, ...)."""
        self.refused[reason] = self.refused.get(reason, 0) + 1

    def error(self, what: str) -> None:
        """Count a failure of the server's own work (``metrics``, ``checkpoint``)."""
        self.errors[what] = self.errors.get(what, 0) + 1

    def record_frames(self, role: str, worker_id: str, frames: int) -> None:
        """Env frames a worker played since its last report."""
        rec = self.seen(role, worker_id)
        rec.tally.frames += frames
        self.roles[role].frames += frames
        self.frames += frames

    def record_episodes(self, role: str, worker_id: str,
                        episodes: Iterable[Mapping[str, Any]]) -> None:
        """Finished episodes (already validated by the protocol)."""
        rec = self.seen(role, worker_id)
        for ep in episodes:
            rec.tally.add_episode(ep)
            self.roles[role].add_episode(ep)
            self.episodes += 1

    def tick(self) -> None:
        """Sample the rate meters (the server calls this a few times a second)."""
        now = self.monotonic()
        self.update_rate.sample(now, self.updates)
        self.frame_rate.sample(now, self.frames)

    def uptime(self) -> float:
        return self.monotonic() - self.started

    def snapshot(self, version: int) -> dict[str, Any]:
        """The live stats as a JSON-ready dict."""
        now = self.clock()
        uptime = self.uptime()
        roles = {}
        for role, tally in sorted(self.roles.items()):
            summary = tally.summary()
            members = [r for r in self.workers.values() if r.role == role]
            summary["workers"] = len(members)
            summary["alive_workers"] = sum(now - r.last_seen <= self.alive_after_s
                                           for r in members)
            summary["lag_histogram"] = {lag_bucket_label(i): n for i, n in
                                        enumerate(self.lag_hist.get(role, ())) if n}
            roles[role] = summary
        workers = {}
        for wid, rec in sorted(self.workers.items()):
            summary = rec.tally.summary()
            summary.update(role=rec.role, last_lag=rec.last_lag, last_seen=rec.last_seen,
                           last_seen_s=max(0.0, now - rec.last_seen),
                           alive=now - rec.last_seen <= self.alive_after_s, meta=rec.meta,
                           key=rec.key)
            workers[wid] = summary
        return {
            "time": now, "started_at": self.started_wall, "uptime_s": uptime,
            "total_uptime_s": uptime + self.uptime_offset, "version": version,
            "updates": self.updates, "updates_per_s": self.update_rate.rate(),
            "updates_per_s_mean": ((self.updates - self._updates_at_start) / uptime
                                   if uptime > 0 else 0.0),
            "frames": self.frames, "frames_per_s": self.frame_rate.rate(),
            "frames_per_s_mean": ((self.frames - self._frames_at_start) / uptime
                                  if uptime > 0 else 0.0),
            "episodes": self.episodes, "refused": dict(self.refused),
            "refused_total": sum(self.refused.values()), "errors": dict(self.errors),
            "checkpoint": self.checkpoint, "forgotten_workers": self.forgotten_workers,
            "roles": roles, "workers": workers,
        }

    def to_state(self) -> dict[str, Any]:
        """Counters for a checkpoint (rates and last-seen times are not carried over)."""
        return {
            "updates": self.updates, "frames": self.frames, "episodes": self.episodes,
            "refused": dict(self.refused),
            "uptime_s": self.uptime() + self.uptime_offset,
            "roles": {role: t.to_state() for role, t in self.roles.items()},
            "lag_hist": {role: list(h) for role, h in self.lag_hist.items()},
            "workers": {wid: {"role": r.role, "tally": r.tally.to_state(),
                              "last_lag": r.last_lag, "first_seen": r.first_seen,
                              "last_seen": r.last_seen, "key": r.key}
                        for wid, r in self.workers.items()},
        }

    def load_state(self, state: Mapping[str, Any]) -> None:
        """Restore counters saved by ``to_state``."""
        self.updates = int(state.get("updates", 0))
        self.frames = int(state.get("frames", 0))
        self.episodes = int(state.get("episodes", 0))
        self.refused = {str(k): int(v) for k, v in state.get("refused", {}).items()}
        self.uptime_offset = float(state.get("uptime_s", 0.0))
        self._updates_at_start, self._frames_at_start = self.updates, self.frames
        self.roles = {role: Tally.from_state(t) for role, t in state.get("roles", {}).items()}
        self.lag_hist = {str(role): ([int(n) for n in h] + [0] * LAG_BUCKETS)[:LAG_BUCKETS]
                         for role, h in state.get("lag_hist", {}).items()}
        self.workers = {}
        for wid, w in state.get("workers", {}).items():
            self.workers[wid] = WorkerRecord(role=w["role"], tally=Tally.from_state(w["tally"]),
                                             last_lag=w.get("last_lag"),
                                             first_seen=float(w.get("first_seen", 0.0)),
                                             last_seen=float(w.get("last_seen", 0.0)),
                                             key=w.get("key"))


def _fmt(value: Any, spec: str = ".2f") -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return format(value, spec)
    return str(value)


def format_table(snapshot: Mapping[str, Any]) -> str:
    """The snapshot as a plain-text table: totals, one line per role, one per worker."""
    if "error" in snapshot:
        return f"stats error: {snapshot['error']}"
    refused = snapshot.get("refused", {})
    lines = [
        f"version {snapshot['version']}  uptime {snapshot['uptime_s']:.0f}s  "
        f"updates {snapshot['updates']} ({snapshot['updates_per_s']:.1f}/s)  "
        f"frames {snapshot['frames']} ({snapshot['frames_per_s']:.0f}/s)  "
        f"episodes {snapshot['episodes']}  refused "
        + (", ".join(f"{k} {v}" for k, v in sorted(refused.items())) or "0"),
    ]
    conn = snapshot.get("connections")
    if conn:
        failed = sum(conn.get("handshake_failed", {}).values())
        lines.append(f"connections: accepted {conn.get('accepted', 0)}, handshakes "
                     f"{conn.get('handshakes', 0)}, failed handshakes {failed}, without "
                     f"handshake {conn.get('without_handshake', 0)}, disconnected "
                     f"{conn.get('disconnected', 0)}")
    head = (f"{'':24} {'role':>12} {'episodes':>8} {'win':>6} {'tie':>6} {'loss':>6} "
            f"{'suicide':>7} {'reward':>7} {'length':>7} {'lag':>6} {'seen':>6}")
    lines += ["", head, "-" * len(head)]
    for role, r in snapshot.get("roles", {}).items():
        lines.append(
            f"{'[' + role + '] x' + str(r['workers']):24} {role:>12} {r['episodes']:>8} "
            f"{_fmt(r['win_rate']):>6} {_fmt(r['tie_rate']):>6} {_fmt(r['loss_rate']):>6} "
            f"{_fmt(r['suicide_rate']):>7} {_fmt(r['mean_reward']):>7} "
            f"{_fmt(r['mean_length'], '.1f'):>7} {_fmt(r['mean_lag'], '.1f'):>6} {'':>6}")
    for wid, w in snapshot.get("workers", {}).items():
        lines.append(
            f"{wid[:24]:24} {w['role']:>12} {w['episodes']:>8} {_fmt(w['win_rate']):>6} "
            f"{_fmt(w['tie_rate']):>6} {_fmt(w['loss_rate']):>6} {_fmt(w['suicide_rate']):>7} "
            f"{_fmt(w['mean_reward']):>7} {_fmt(w['mean_length'], '.1f'):>7} "
            f"{_fmt(w['last_lag']):>6} {w['last_seen_s']:>5.0f}s")
    return "\n".join(lines)
