"""``pi-a3c plot EXPERIMENT_DIR``: learning curves of an experiment as in the paper's
figures, the mean over seeds as a line and one standard deviation as a shaded band, one
colour per variant, in three panels: the A3C workers' training episodes (moving average), and
the evaluation of the greedy and of the sampled policy. Needs matplotlib (the ``[plot]``
extra); nothing else here does."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .results import (LAYOUT_METRICS, METRICS, X_AXES, eval_modes, experiment_name,
                      load_experiment, mean_band, moving_average, without_short_running)

Y_LABELS = {"win": "win rate", "reward": "mean episode reward", "suicide": "suicide rate",
            "tie": "tie rate (time-outs and draws)",
            **{m: f"win rate of games started {m[len('win-'):]}" for m in LAYOUT_METRICS}}
MODES = ("greedy", "sampled")
RATES = ("win", "suicide", "tie", *LAYOUT_METRICS)
"""Metrics that are shares of games: their band is cut to [0, 1], since a mean plus one
standard deviation above 1 (two seeds of three at 100%) would draw rates no run can have."""


def _x_scale(x: str, top: float) -> tuple[float, str]:
    """Divisor and axis label for the x values."""
    if x == "time":
        if top >= 3 * 3600:
            return 3600.0, "training time (hours)"
        if top >= 300:
            return 60.0, "training time (minutes)"
        return 1.0, "training time (seconds)"
    what = "env frames, all workers" if x == "frames" else "env frames of the A3C workers"
    if top >= 1e6:
        return 1e6, f"{what} (millions)"
    if top >= 1e4:
        return 1e3, f"{what} (thousands)"
    return 1.0, what


def experiment_figure(exp_dir: Path, metric: str = "win", x: str = "time",
                      window: int = 100, game: str | None = None) -> Any:
    """The figure (a ``matplotlib.figure.Figure``; no pyplot state): one line and one band
    per variant in each panel that has data for it. ``game`` picks the evaluation rows of
    another game the runs were evaluated on (None: the training game); a metric of one start
    layout (``win-main-diagonal``, ...) has evaluation panels only."""
    from matplotlib.figure import Figure

    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    if x not in X_AXES:
        raise ValueError(f"x must be one of {X_AXES}, got {x!r}")
    if game is not None:
        from env import get_config

        game = get_config(game).name  # an alias (1v1) names the rows' game
    data = load_experiment(Path(exp_dir))
    panels: list[tuple[str, dict[str, Any]]] = []
    if metric not in LAYOUT_METRICS and game is None:
        training = {}
        for variant, runs in data.items():
            empty = (np.zeros(0), np.zeros(0))
            curves, left_out = without_short_running(runs, [
                (r.episodes.x[x], moving_average(r.episodes.y(metric), window))
                if r.episodes is not None and len(r.episodes) else empty for r in runs])
            training[variant] = (mean_band(curves), len(curves), left_out)
        panels.append((f"training episodes (A3C workers), moving average of {window}",
                       training))
    for mode in eval_modes(data):
        panel = {}
        for variant, runs in data.items():
            curves, left_out = without_short_running(
                runs, [r.eval_curve(mode, x, metric, game) for r in runs])
            panel[variant] = (mean_band(curves, at_points=True), len(curves), left_out)
        games = sorted({int(row["games"]) for runs in data.values() for r in runs
                        for row in r.eval_rows if row["mode"] == mode})
        panels.append((f"evaluation, {mode} policy" + (f" on {game}" if game else "")
                       + (f" ({'/'.join(map(str, games))} games per point)" if games else ""),
                       panel))

    top = max((float(band[0][-1]) for _, panel in panels for band, _, _ in panel.values()
               if band is not None), default=1.0)
    div, xlabel = _x_scale(x, top)
    fig = Figure(figsize=(5.3 * len(panels), 4.8), layout="constrained")
    axes = fig.subplots(1, len(panels), sharey=True, squeeze=False)[0]
    colours = [f"C{i % 10}" for i in range(len(data))]
    for ax, (title, panel) in zip(axes, panels):
        for colour, (variant, (band, seeds, left_out)) in zip(colours, panel.items()):
            if band is None:
                continue
            grid, mean, std = band
            style = {"marker": "o"} if len(grid) == 1 else {}
            running = f", {left_out} still running not shown" if left_out else ""
            ax.plot(grid / div, mean, color=colour, linewidth=1.8,
                    label=f"{variant} ({seeds} seed{'s' if seeds != 1 else ''}{running})",
                    **style)
            low, high = mean - std, mean + std
            if metric in RATES:
                low, high = np.clip(low, 0.0, 1.0), np.clip(high, 0.0, 1.0)
            ax.fill_between(grid / div, low, high, color=colour, alpha=0.2, linewidth=0)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.grid(True, alpha=0.3)
        if not ax.lines:
            ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center",
                    va="center", color="grey")
        else:
            ax.legend(fontsize=8, loc="best", title="mean ± 1 std over seeds",
                      title_fontsize=8)
    axes[0].set_ylabel(Y_LABELS[metric])
    if metric in RATES:
        axes[0].set_ylim(-0.02, 1.02)
    fig.suptitle(f"{experiment_name(Path(exp_dir))}: {Y_LABELS[metric]}")
    return fig


def save_plot(exp_dir: Path, out: Path, metric: str = "win", x: str = "time",
              window: int = 100, dpi: int = 110, game: str | None = None) -> Any:
    """Draw `experiment_figure` into ``out`` (the format follows the suffix)."""
    fig = experiment_figure(exp_dir, metric, x, window, game)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    return fig
