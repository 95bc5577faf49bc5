"""``pi-a3c summarize EXPERIMENT_DIR``: per variant, the mean and standard deviation over
seeds (ddof 0, as the plots' bands) of the final and best evaluation win rates, the final
evaluation suicide rate, the A3C workers' suicide rate over all their training episodes, env
frames and updates applied (total and per role), and the training time and frames at which
the evaluation win rate first reached 20%, 50% and 80% (with how many seeds got there)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .results import LAYOUTS, RunData, eval_modes, experiment_name, load_experiment

THRESHOLDS = (0.2, 0.5, 0.8)
MODES = ("greedy", "sampled")
COUNTERS = {"frames": "charts/frames", "a3c_frames": "a3c/frames",
            "demonstrator_frames": "demonstrator/frames", "updates": "charts/updates",
            "a3c_updates": "a3c/accepted", "demonstrator_updates": "demonstrator/accepted"}
"""Summary name -> column of the run's last metrics.csv row."""


def stat(values: list[float]) -> dict[str, Any]:
    """Mean and std (ddof 0) of the finite values, with how many there were."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return {"mean": float(np.mean(v)) if v else None, "std": float(np.std(v)) if v else None,
            "n": len(v), "values": v}


def _mode_rows(run: RunData, mode: str, game: str | None = None) -> list[dict[str, Any]]:
    return sorted(run.rows_of(mode, game), key=lambda r: int(r["version"]))


def first_reach(rows: list[dict[str, Any]], threshold: float) -> dict[str, Any] | None:
    """Time and frames of the first row whose win rate is at least ``threshold``."""
    for r in rows:
        if float(r["win_rate"]) >= threshold - 1e-12:
            return {"time_s": _f(r["time_s"]), "frames": _f(r["frames"]),
                    "version": int(r["version"])}
    return None


def _f(value: Any) -> float:
    try:
        return float(value) if value not in (None, "") else float("nan")
    except ValueError:
        return float("nan")


def summarize_variant(runs: list[RunData], modes: tuple[str, ...] = MODES) -> dict[str, Any]:
    out: dict[str, Any] = {"seeds": [r.seed for r in runs],
                           "finished": sum(r.finished for r in runs)}
    for name, column in COUNTERS.items():
        out[name] = stat([r.final.get(column, float("nan")) for r in runs])
    out["training_suicide_rate"] = stat([float(r.episodes.suicide.mean()) if r.episodes
                                         else float("nan") for r in runs])
    out["training_episodes"] = stat([len(r.episodes) if r.episodes else 0 for r in runs])
    out["training_quarters"] = training_quarters(runs)
    ev: dict[str, Any] = {}
    for mode in modes:
        per_seed = [_mode_rows(r, mode) for r in runs]
        have = [rows for rows in per_seed if rows]
        m: dict[str, Any] = {
            "rounds": stat([len(rows) for rows in per_seed]),
            "final_win_rate": stat([_f(rows[-1]["win_rate"]) for rows in have]),
            "best_win_rate": stat([max(_f(r["win_rate"]) for r in rows) for rows in have]),
            "final_suicide_rate": stat([_f(rows[-1]["suicide_rate"]) for rows in have]),
            "final_version": stat([int(rows[-1]["version"]) for rows in have]),
            "final_win_rate_by_layout": {
                layout: stat([_f(rows[-1].get(f"win_rate_{layout}")) for rows in have])
                for layout in LAYOUTS},
            "final_win_rate_by_game": {
                game: stat([_f(rows[-1]["win_rate"]) for rows in
                            (_mode_rows(r, mode, game) for r in runs) if rows])
                for game in _other_games(runs)},
        }
        reach = {}
        for t in THRESHOLDS:
            hits = [first_reach(rows, t) for rows in per_seed]
            got = [h for h in hits if h is not None]
            reach[f"{round(t * 100)}%"] = {
                "reached": len(got), "of": len(runs),
                "time_s": stat([h["time_s"] for h in got]),
                "frames": stat([h["frames"] for h in got])}
        m["reach"] = reach
        ev[mode] = m
    out["eval"] = ev
    return out


def _other_games(runs: list[RunData]) -> list[str]:
    """The games besides the training one that some run was evaluated on."""
    out: list[str] = []
    for r in runs:
        out += [g for g in r.eval_games()[1:] if g not in out]
    return out


QUARTER_KEYS = ("win", "tie", "suicide", "length")


def training_quarters(runs: list[RunData]) -> list[dict[str, Any]]:
    """The A3C workers' training episodes of each run cut into four quarters of its training
    time (by when each episode ended), and per quarter the mean over seeds of each run's
    win, tie and suicide rates and mean episode length there: how safety and play changed
    over training (the paper's claim is about suicides while exploring). Quarters of time,
    not of episodes, so that variants whose episodes differ in length line up."""
    out = []
    for q in range(4):
        per_key: dict[str, list[float]] = {k: [] for k in QUARTER_KEYS}
        for r in runs:
            e = r.episodes
            if e is None or not len(e):
                continue
            t = e.x["time"]
            end = float(np.nanmax(t)) if np.isfinite(t).any() else float("nan")
            if not end > 0:
                continue
            inside = (t >= end * q / 4) & ((t < end * (q + 1) / 4) | (q == 3))
            if not inside.any():
                continue
            arrays = {"win": e.win, "tie": e.tie, "suicide": e.suicide, "length": e.length}
            for k, a in arrays.items():
                per_key[k].append(float(np.mean(a[inside])) if a is not None else float("nan"))
        out.append({k: stat(v) for k, v in per_key.items()})
    return out


def summarize(exp_dir: Path) -> dict[str, Any]:
    """The summary of every variant of an experiment directory (JSON-ready)."""
    data = load_experiment(Path(exp_dir))
    modes = eval_modes(data)
    return {"experiment": experiment_name(Path(exp_dir)), "directory": str(exp_dir),
            "std": "population (ddof 0) over seeds", "modes": list(modes),
            "variants": {v: summarize_variant(runs, modes) for v, runs in data.items()}}


def _ms(s: dict[str, Any], fmt: str = "{:.1%}", of: int | None = None) -> str:
    """``mean ± std``; with ``of``, how many seeds had a value when not all did."""
    if s["mean"] is None:
        return "-"
    text = fmt.format(s["mean"])
    text = text if s["n"] < 2 else f"{text} ± {fmt.format(s['std'])}"
    return text if of is None or s["n"] == of else f"{text} ({s['n']}/{of})"


def _count(x: float) -> str:
    for unit, size in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(x) >= size:
            return f"{x / size:.2f}{unit}"
    return f"{x:.0f}"


def _ms_count(s: dict[str, Any]) -> str:
    if s["mean"] is None:
        return "-"
    return _count(s["mean"]) if s["n"] < 2 else f"{_count(s['mean'])} ± {_count(s['std'])}"


def _ms_time(s: dict[str, Any]) -> str:
    if s["mean"] is None:
        return "-"
    fmt = (lambda x: f"{x / 60:.1f}m") if s["mean"] >= 120 else (lambda x: f"{x:.0f}s")
    return fmt(s["mean"]) if s["n"] < 2 else f"{fmt(s['mean'])} ± {fmt(s['std'])}"


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as plain-text tables: counters, then evaluation per mode."""
    lines = [f"experiment {summary['experiment']} ({summary['directory']}); mean ± std over "
             f"seeds (ddof 0)", ""]
    w = max([20] + [len(v) for v in summary["variants"]])  # whole names: the spec's own
    head = (f"{'variant':{w}s} {'seeds':>5s} {'done':>4s} {'frames':>17s} {'a3c frames':>17s} "
            f"{'demo frames':>17s} {'updates':>17s} {'demo updates':>17s} "
            f"{'train suicide':>21s}")
    lines += [head, "-" * len(head)]
    for v, s in summary["variants"].items():
        lines.append(f"{v:{w}s} {len(s['seeds']):5d} {s['finished']:4d} "
                     f"{_ms_count(s['frames']):>17s} {_ms_count(s['a3c_frames']):>17s} "
                     f"{_ms_count(s['demonstrator_frames']):>17s} "
                     f"{_ms_count(s['updates']):>17s} "
                     f"{_ms_count(s['demonstrator_updates']):>17s} "
                     f"{_ms(s['training_suicide_rate'], of=len(s['seeds'])):>21s}")
    lines += ["", "training episodes of the A3C workers by quarter of each run's training time "
              "(mean over seeds): win / tie / suicide rate, mean length"]
    head = f"{'variant':{w}s}" + "".join(f" {'quarter ' + str(q + 1):>27s}" for q in range(4))
    lines += [head, "-" * len(head)]
    for v, s in summary["variants"].items():
        cells = []
        for quarter in s.get("training_quarters", []):
            if quarter["win"]["mean"] is None:
                cells.append("-")
                continue
            length = quarter["length"]["mean"]
            cells.append(f"{quarter['win']['mean']:.0%} / {quarter['tie']['mean']:.0%} / "
                         f"{quarter['suicide']['mean']:.0%}, "
                         + ("-" if length is None else f"{length:.0f}"))
        lines.append(f"{v:{w}s}" + "".join(f" {c:>27s}" for c in cells))
    for mode in summary.get("modes", MODES):
        lines += ["", f"evaluation, {mode} policy"]
        head = (f"{'variant':{w}s} {'final win':>21s} {'best win':>21s} {'final suicide':>21s}"
                + "".join(f" {'to ' + k + ' win (time / frames)':>30s}"
                          for k in ("20%", "50%", "80%")))
        lines += [head, "-" * len(head)]
        for v, s in summary["variants"].items():
            m = s["eval"][mode]
            cells = []
            for key in ("20%", "50%", "80%"):
                r = m["reach"][key]
                if not r["reached"]:
                    cells.append("not reached")
                else:
                    cells.append(f"{_ms_time(r['time_s'])} / {_ms_count(r['frames'])}"
                                 f" ({r['reached']}/{r['of']})")
            n = len(s["seeds"])
            lines.append(f"{v:{w}s} {_ms(m['final_win_rate'], of=n):>21s} "
                         f"{_ms(m['best_win_rate'], of=n):>21s} "
                         f"{_ms(m['final_suicide_rate'], of=n):>21s}"
                         + "".join(f" {c:>30s}" for c in cells))
        games = []
        for s in summary["variants"].values():
            games += [g for g in s["eval"][mode].get("final_win_rate_by_game", {})
                      if g not in games]
        layouts_seen = any(m["n"] for s in summary["variants"].values()
                           for m in s["eval"][mode].get("final_win_rate_by_layout", {})
                           .values())
        if not (layouts_seen or games):
            continue
        lines += ["", f"evaluation, {mode} policy: final win rate by start layout"
                  + (" and on the other games evaluated" if games else "")]
        head = (f"{'variant':{w}s}" + "".join(f" {name:>21s}" for name in LAYOUTS)
                + "".join(f" {g[:21]:>21s}" for g in games))
        lines += [head, "-" * len(head)]
        for v, s in summary["variants"].items():
            m = s["eval"][mode]
            n = len(s["seeds"])
            by_layout = m.get("final_win_rate_by_layout", {})
            by_game = m.get("final_win_rate_by_game", {})
            lines.append(f"{v:{w}s}" + "".join(
                f" {_ms(by_layout[name], of=n) if name in by_layout else '-':>21s}"
                for name in LAYOUTS) + "".join(
                f" {_ms(by_game[g], of=n) if g in by_game else '-':>21s}" for g in games))
    return "\n".join(lines)
