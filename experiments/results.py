"""Reading an experiment directory back (``pi-a3c plot`` and ``pi-a3c summarize``): per
variant and seed, the evaluation rows (``eval.csv``), the A3C workers' training episodes
(``episodes.csv``) placed on the run's time and frame axes (``metrics.csv``), and the final
counters (the last ``metrics.csv`` row, written when the server stops).

The x axes: ``time`` is the server's training time in seconds (a resumed run's earlier
sessions included); ``frames`` the env frames of all workers; ``learner-frames`` the A3C
workers' frames only (the frames the network itself played). Training episodes are the A3C
workers' alone, as in the paper's curves (a demonstrator's episodes are the planner's play).
"""
from __future__ import annotations

import csv
import gzip
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

X_AXES = ("time", "frames", "learner-frames")
LAYOUTS = ("adjacent", "anti-diagonal", "main-diagonal")
"""The start layouts evaluation rows count apart (`env.board.START_LAYOUTS`)."""
LAYOUT_METRICS = tuple(f"win-{layout}" for layout in LAYOUTS)
"""Evaluation-only metrics: the win rate of the games that started in one layout."""
METRICS = ("win", "reward", "suicide", "tie", *LAYOUT_METRICS)
EVAL_X = {"time": "time_s", "frames": "frames", "learner-frames": "a3c_frames"}
EVAL_Y = {"win": "win_rate", "reward": "mean_reward", "suicide": "suicide_rate",
          "tie": "tie_rate", **{f"win-{layout}": f"win_rate_{layout}" for layout in LAYOUTS}}
SEED_DIR = re.compile(r"^seed-(-?\d+)$")


def _float(value: Any) -> float:
    try:
        return float(value) if value not in (None, "") else float("nan")
    except (TypeError, ValueError):
        return float("nan")


def _rows(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV file, or of its gzipped copy ``<path>.gz`` (`experiments.archive`)
    where the file itself is missing; none when neither exists."""
    if path.is_file():
        with path.open(newline="") as fh:
            return list(csv.DictReader(fh))
    packed = path.with_name(path.name + ".gz")
    if packed.is_file():
        try:
            with gzip.open(packed, "rt", newline="") as fh:
                return list(csv.DictReader(fh))
        except (OSError, EOFError, UnicodeDecodeError) as e:  # BadGzipFile is an OSError
            raise ValueError(f"{packed} is not a readable gzipped CSV file: {e}") from None
    return []


@dataclass
class Episodes:
    """The A3C workers' finished episodes of one run, in the order the server recorded them,
    with each episode's position on every x axis."""

    x: dict[str, np.ndarray]
    win: np.ndarray
    reward: np.ndarray
    suicide: np.ndarray
    tie: np.ndarray | None = None
    length: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.win)

    def y(self, metric: str) -> np.ndarray:
        if metric == "tie":
            if self.tie is None:
                raise ValueError("these episodes were loaded without their results' ties")
            return self.tie
        return {"win": self.win, "reward": self.reward, "suicide": self.suicide}[metric]


EVAL_MODES = ("greedy", "sampled", "greedy+filter", "sampled+filter")
"""Evaluation modes in the order tables and plots show them; the ``+filter`` ones exist only
for runs trained with the action filter (`workers.evaluate.FILTERED_MODES`)."""


def eval_modes(data: dict[str, list[RunData]]) -> tuple[str, ...]:
    """Greedy and sampled, then the filtered modes that some run of ``data`` evaluated."""
    present = {row["mode"] for runs in data.values() for r in runs for row in r.eval_rows}
    return tuple(m for m in EVAL_MODES if m in ("greedy", "sampled") or m in present)


@dataclass
class RunData:
    """What one run left behind."""

    variant: str
    seed: int
    run_dir: Path
    finished: bool
    eval_rows: list[dict[str, Any]] = field(default_factory=list)
    episodes: Episodes | None = None
    final: dict[str, float] = field(default_factory=dict)

    @property
    def main_game(self) -> str:
        """The game the run trained on, as its evaluation rows name it (each round plays it
        first); "" for rows written before rows named their game."""
        return str(self.eval_rows[0].get("game") or "") if self.eval_rows else ""

    def eval_games(self) -> list[str]:
        """Every game the run was evaluated on, the training game first."""
        seen = [self.main_game]
        for row in self.eval_rows:
            if (row.get("game") or "") not in seen:
                seen.append(row.get("game") or "")
        return seen

    def rows_of(self, mode: str, game: str | None = None) -> list[dict[str, Any]]:
        """The evaluation rows of ``mode`` on ``game`` (None: the training game)."""
        game = self.main_game if game is None else game
        return [r for r in self.eval_rows
                if r["mode"] == mode and (r.get("game") or "") == game]

    def eval_curve(self, mode: str, x: str, metric: str, game: str | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
        """``(x, y)`` of the evaluation rows of ``mode`` (greedy or sampled) on ``game``
        (None: the training game), in version order; rows without a value on the axis (no
        stats) or of the metric (a layout not played) are left out."""
        rows = self.rows_of(mode, game)
        xs = np.array([_float(r[EVAL_X[x]]) for r in rows])
        ys = np.array([_float(r.get(EVAL_Y[metric])) for r in rows])
        ok = np.isfinite(xs) & np.isfinite(ys)
        return xs[ok], ys[ok]


def _axes_of_episodes(times: np.ndarray, metrics: list[dict[str, str]]) -> dict[str, np.ndarray]:
    """Each episode's training time and frame counts, interpolated between the metrics rows
    around its (wall-clock) time."""
    if not metrics:
        nan = np.full(len(times), np.nan)
        return {x: nan for x in X_AXES}
    wall = np.array([_float(r["time"]) for r in metrics])
    up = np.array([_float(r.get("total_uptime_s") or r.get("uptime_s")) for r in metrics])
    session_up = np.array([_float(r.get("uptime_s")) for r in metrics])
    frames = np.array([_float(r.get("charts/frames")) for r in metrics])
    learner = np.nan_to_num(np.array([_float(r.get("a3c/frames")) for r in metrics]))
    if np.isclose(up[0], session_up[0]):
        # A fresh first session: the server started at zero of everything.
        wall = np.concatenate([[wall[0] - session_up[0]], wall])
        up, frames, learner = (np.concatenate([[0.0], a]) for a in (up, frames, learner))
    order = np.argsort(wall, kind="stable")
    wall = wall[order]
    return {"time": np.interp(times, wall, up[order]),
            "frames": np.interp(times, wall, frames[order]),
            "learner-frames": np.interp(times, wall, learner[order])}


def load_episodes(run_dir: Path) -> Episodes | None:
    """The A3C episodes of a run, None when it has none."""
    rows = [r for r in _rows(Path(run_dir) / "episodes.csv") if r.get("role") == "a3c"]
    if not rows:
        return None
    times = np.array([_float(r["time"]) for r in rows])
    return Episodes(
        x=_axes_of_episodes(times, _rows(Path(run_dir) / "metrics.csv")),
        win=np.array([r["result"] == "win" for r in rows], dtype=float),
        reward=np.array([_float(r["reward"]) for r in rows]),
        suicide=np.array([r["suicide"] in ("1", "True", "true") for r in rows], dtype=float),
        tie=np.array([r["result"] == "tie" for r in rows], dtype=float),
        length=np.array([_float(r.get("length")) for r in rows]))


def load_run(run_dir: Path, variant: str, seed: int) -> RunData:
    run_dir = Path(run_dir)
    metrics = _rows(run_dir / "metrics.csv")
    final = {k: _float(v) for k, v in metrics[-1].items()} if metrics else {}
    rows = _rows(run_dir / "eval.csv")
    return RunData(variant, seed, run_dir, (run_dir / "FINISHED").exists(), rows,
                   load_episodes(run_dir), final)


def load_experiment(exp_dir: Path) -> dict[str, list[RunData]]:
    """Variant -> its runs (by seed), in the order of the stored plan, then any other
    variant directories in name order. A variant directory is one holding ``seed-*`` run
    directories; hidden directories are skipped."""
    exp_dir = Path(exp_dir)
    if not exp_dir.is_dir():
        raise FileNotFoundError(f"no experiment directory {exp_dir}")
    try:
        plan = json.loads((exp_dir / "experiment.json").read_text())
        order = list(plan.get("variants", {}))
    except (OSError, json.JSONDecodeError):
        order = []
    found: dict[str, list[RunData]] = {}
    for vdir in sorted(p for p in exp_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
        runs = []
        for sdir in vdir.iterdir():
            m = SEED_DIR.match(sdir.name)
            if m and sdir.is_dir():
                runs.append(load_run(sdir, vdir.name, int(m.group(1))))
        if runs:
            found[vdir.name] = sorted(runs, key=lambda r: r.seed)
    if not found:
        raise FileNotFoundError(f"{exp_dir} holds no runs (<variant>/seed-<S>/ directories)")
    names = [v for v in order if v in found] + sorted(v for v in found if v not in order)
    return {v: found[v] for v in names}


def experiment_name(exp_dir: Path) -> str:
    try:
        return str(json.loads((Path(exp_dir) / "experiment.json").read_text())["name"])
    except (OSError, json.JSONDecodeError, KeyError):
        return Path(exp_dir).name


def moving_average(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` values (fewer at the start)."""
    if window < 1:
        raise ValueError("window must be >= 1")
    c = np.cumsum(np.concatenate([[0.0], np.asarray(y, dtype=float)]))
    idx = np.arange(1, len(y) + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)


def mean_band(curves: list[tuple[np.ndarray, np.ndarray]], points: int = 200,
              at_points: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Mean and standard deviation (over the curves, ddof 0) on a common grid spanning the x
    range that every curve covers (``points`` even steps, plus every curve's own x values
    with ``at_points``, so sparse curves keep their corners); None without a curve."""
    curves = [(np.asarray(x, float), np.asarray(y, float)) for x, y in curves if len(x)]
    if not curves:
        return None
    lo = max(float(x.min()) for x, _ in curves)
    hi = min(float(x.max()) for x, _ in curves)
    if hi <= lo:
        # No x range common to all (e.g. each seed has only its final evaluation): one point,
        # the mean of each curve's last point.
        last = [_sorted(x, y) for x, y in curves]
        xs = np.array([x[-1] for x, _ in last])
        ys = np.array([y[-1] for _, y in last])
        return np.array([xs.mean()]), np.array([ys.mean()]), np.array([ys.std()])
    grid = np.linspace(lo, hi, points)
    if at_points:
        inside = [x[(x >= lo) & (x <= hi)] for x, _ in curves]
        grid = np.unique(np.concatenate([grid, *inside]))
    ys = np.stack([np.interp(grid, *_sorted(x, y)) for x, y in curves])
    return grid, ys.mean(axis=0), ys.std(axis=0)


def without_short_running(runs: list[RunData], curves: list[tuple[np.ndarray, np.ndarray]]
                          ) -> tuple[list[tuple[np.ndarray, np.ndarray]], int]:
    """The curves to average (one per run, in ``runs``' order) and how many were left out:
    a run still going whose curve ends before every finished run's does. Averaging over the
    x range all curves cover would otherwise cut a variant's band to where its newest run
    is (a live experiment); a finished run is always kept, and so is every run while none
    has finished."""
    ends = [float(x.max()) for r, (x, _) in zip(runs, curves) if r.finished and len(x)]
    if not ends:
        return [c for c in curves if len(c[0])], 0
    reach = min(ends)
    kept = [c for r, c in zip(runs, curves)
            if len(c[0]) and (r.finished or float(c[0].max()) >= reach)]
    return kept, sum(1 for c in curves if len(c[0])) - len(kept)


def _sorted(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(x, kind="stable")
    return x[order], y[order]
