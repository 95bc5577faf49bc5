"""Metrics to a run directory: CSV always, TensorBoard event files when tensorboard is installed.

Files in ``run_dir``:
- ``metrics.csv``: one row per interval, namespaced columns (CleanRL style):
  ``time``, ``uptime_s``, ``total_uptime_s`` (a resumed run's earlier sessions included),
  ``version``, ``charts/updates_per_s``, ``charts/frames_per_s``, ``charts/updates``,
  ``charts/frames``, ``charts/episodes``, ``charts/lr`` (the learning rate the server
  steps at now: `lr_decay_s` / `lr_decay_frames` lower it), ``refused/<reason>``, and per role
  ``<role>/win_rate``, ``<role>/tie_rate``, ``<role>/suicide_rate`` (deaths by the agent's
  own bomb, blast or flames: the paper's count), ``<role>/suicide_blast_rate`` (by its own
  blast on the explosion step only), ``<role>/mean_reward``,
  ``<role>/mean_length`` (over the role's last 100 episodes), ``<role>/episodes``,
  ``<role>/frames``, ``<role>/accepted`` (updates applied), ``<role>/mean_lag``,
  ``<role>/workers``. The paper's learning curve is
  ``a3c/win_rate`` against ``a3c/frames`` or ``charts/frames``. A column that appears later (a
  new role) makes the file be rewritten once with the wider header; empty cells mean "none yet".
- ``episodes.csv``: every reported episode (time, version, role, worker, reward, length, result,
  suicide, frames, suicide_blast, lapse), for curves at any smoothing. A file started before
  the ``suicide_blast`` or ``lapse`` column keeps its header (a resumed run writes the
  columns it has). ``lapse`` is the training opponent's lapse at the episode's end (0: the
  opponent as it is; `TrainConfig.opponent_lapse`).
- ``tb/``: the same scalars as TensorBoard events, step = the server's version.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any, Iterable, Mapping

ROLE_FIELDS = ("win_rate", "tie_rate", "suicide_rate", "suicide_blast_rate", "mean_reward",
               "mean_length")
ROLE_TOTALS = ("episodes", "frames", "accepted", "mean_lag", "workers")
EPISODE_COLUMNS = ("time", "version", "role", "worker_id", "reward", "length", "result",
                   "suicide", "frames", "suicide_blast", "lapse")


def metrics_row(snapshot: Mapping[str, Any]) -> dict[str, float | int | None]:
    """Flatten a stats snapshot into namespaced scalar columns (pure)."""
    row: dict[str, float | int | None] = {
        "time": snapshot["time"], "uptime_s": snapshot["uptime_s"],
        "total_uptime_s": snapshot.get("total_uptime_s", snapshot["uptime_s"]),
        "version": snapshot["version"],
        "charts/updates_per_s": snapshot["updates_per_s"],
        "charts/frames_per_s": snapshot["frames_per_s"],
        "charts/updates": snapshot["updates"], "charts/frames": snapshot["frames"],
        "charts/episodes": snapshot["episodes"],
    }
    server = snapshot.get("server")
    if server is not None and "lr_now" in server:
        row["charts/lr"] = server["lr_now"]  # the step size now (it falls under a decay)
    for reason, count in sorted(snapshot.get("refused", {}).items()):
        row[f"refused/{reason}"] = count
    for role, summary in sorted(snapshot.get("roles", {}).items()):
        recent = summary.get("recent", {})
        for key in ROLE_FIELDS:
            row[f"{role}/{key}"] = recent.get(key, summary.get(key))
        for key in ROLE_TOTALS:
            row[f"{role}/{key}"] = summary.get(key)
    return row


def last_row_time(path: Path) -> tuple[int, float] | None:
    """(``version``, ``total_uptime_s``) of the last complete, readable row of a
    ``metrics.csv`` (a crash can stop a row mid-write), or None where the file is missing
    or damaged (a power loss can leave a tail of NUL bytes) or holds no such row."""
    path = Path(path)
    if not path.is_file():
        return None
    found = None
    try:
        with path.open(newline="", encoding="utf-8", errors="replace") as fh:
            rows = csv.reader(fh)
            header = next(rows, None)
            if not header or "version" not in header or "total_uptime_s" not in header:
                return None
            at_version, at_seconds = header.index("version"), header.index("total_uptime_s")
            for cells in rows:
                if len(cells) != len(header):
                    continue
                try:
                    version, seconds = int(cells[at_version]), float(cells[at_seconds])
                except ValueError:
                    continue
                if seconds >= 0 and math.isfinite(seconds):
                    found = (version, seconds)
    except (csv.Error, OSError):
        pass  # what was read before the damage stands
    return found


def _tensorboard_writer(directory: Path) -> Any | None:
    """A SummaryWriter when tensorboard is importable, else None (CSV still works)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # ImportError, or tensorboard present but broken
        return None
    return SummaryWriter(log_dir=str(directory))


class MetricsWriter:
    """Appends metric rows and episodes to CSV files (and TensorBoard) in ``run_dir``."""

    def __init__(self, run_dir: Path, tensorboard: bool = True) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.metrics_path = self.run_dir / "metrics.csv"
        self.episodes_path = self.run_dir / "episodes.csv"
        self.columns: list[str] = []
        if self.metrics_path.exists():  # resuming: keep the rows, extend them
            with self.metrics_path.open(newline="") as fh:
                self.columns = next(csv.reader(fh), [])
        self.episode_columns = EPISODE_COLUMNS
        if self.episodes_path.exists():
            with self.episodes_path.open(newline="") as fh:
                self.episode_columns = tuple(next(csv.reader(fh), EPISODE_COLUMNS))
        else:
            with self.episodes_path.open("w", newline="") as fh:
                csv.writer(fh).writerow(EPISODE_COLUMNS)
        self.tb = _tensorboard_writer(self.run_dir / "tb") if tensorboard else None

    def write(self, row: Mapping[str, Any]) -> None:
        """Append one row; widen the file's header first if the row has new columns."""
        new = [c for c in row if c not in self.columns]
        if new:
            self._widen(self.columns + new)
        with self.metrics_path.open("a", newline="") as fh:
            csv.writer(fh).writerow(["" if row.get(c) is None else row[c] for c in self.columns])
        if self.tb is not None:
            step = int(row.get("version") or 0)
            for key, value in row.items():
                if key not in ("time", "version") and isinstance(value, (int, float)):
                    self.tb.add_scalar(key, value, step)
            self.tb.flush()

    def _widen(self, columns: list[str]) -> None:
        rows: list[dict[str, str]] = []
        if self.metrics_path.exists() and self.columns:
            with self.metrics_path.open(newline="") as fh:
                rows = list(csv.DictReader(fh))
        out = io.StringIO()
        writer = csv.DictWriter(out, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(rows)
        tmp = self.metrics_path.with_suffix(".csv.tmp")
        tmp.write_text(out.getvalue())
        tmp.replace(self.metrics_path)
        self.columns = columns

    def write_episodes(self, rows: Iterable[tuple[float, int, str, str, Mapping[str, Any]]]
                       ) -> None:
        """Append ``(time, version, role, worker_id, episode)`` rows to ``episodes.csv``."""
        rows = list(rows)
        if not rows:
            return
        with self.episodes_path.open("a", newline="") as fh:
            writer = csv.writer(fh)
            width = len(self.episode_columns)
            for time_s, version, role, worker_id, ep in rows:
                writer.writerow([f"{time_s:.3f}", version, role, worker_id, ep["reward"],
                                 ep["length"], ep["result"], int(ep["suicide"]), ep["frames"],
                                 int(ep.get("suicide_blast", False)),
                                 f"{ep.get('lapse', 0.0):.4g}"][:width])

    def close(self) -> None:
        """Flush and close TensorBoard (CSV files are closed after every write)."""
        if self.tb is not None:
            self.tb.close()
            self.tb = None
