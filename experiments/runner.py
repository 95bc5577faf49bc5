"""``pi-a3c experiment SPEC.toml``: the runs of one comparison, one ``pi-a3c train`` run per
variant and seed, one after another, resumable.

A spec (TOML) names the variants (each a set of `TrainConfig` fields), the seeds, the budget
per run and the evaluation settings::

    [experiment]
    name = "comparison-1-static"
    seeds = [1, 2, 3]
    processes = 2               # A3C workers + demonstrators of EVERY variant
    # allow_unequal_processes = true   (explicitly accept an unfair comparison)

    [budget]                    # per run; either or both
    duration = "20m"            # training time (a resumed run's earlier sessions count)
    max_frames = 2_000_000      # env frames of all roles

    [eval]                      # evaluation during training (workers/launch/eval_loop.py)
    every = "2m"
    games = 30
    layouts = "stratified"      # equal shares of every start layout (default "natural")
    also = ["OneVsOne-v0"]      # other games of the same board size, played each round

    [train]                     # TrainConfig fields shared by every variant
    opponent = "static"

    [variants.a3c]
    demonstrators = 0           # workers = processes - demonstrators unless given

    [variants.pi-a3c-75]
    demonstrators = 1
    rollouts = 75

Fairness by construction: every variant gets the same number of processes (the paper split
24 CPU workers between A3C workers and demonstrators); a spec whose variants differ is refused
unless it sets ``allow_unequal_processes = true``.

Layout of the experiment directory (``--out``)::

    EXP/experiment.json              the resolved plan (spec text, overrides, variants, seeds)
    EXP/<variant>/seed-<S>/          a `pi-a3c train` run directory, plus
        run.json                     its planned config and one entry per session (git commit,
                                     dirty tree or not, start, stop reason, elapsed time)
        train.log                    the supervisor's progress lines
        FINISHED                     written when the run reached its budget (JSON)

``--resume`` skips finished runs, continues unfinished ones from their last checkpoint with
what is left of the budget (train's own resume: version, weights, optimizer state and
counters), and starts over a run that never wrote a checkpoint.
"""
from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import functools
import json
import os
import re
import shutil
import subprocess
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

from workers.config import TrainConfig, build_config, parse_duration, parse_interval

SECTIONS = ("experiment", "budget", "eval", "train", "variants")
EXPERIMENT_KEYS = ("name", "description", "seeds", "processes", "allow_unequal_processes")
BUDGET_KEYS = ("duration", "max_frames")
EVAL_KEYS = ("every", "games", "nice", "layouts", "also")
RESERVED = {
    "run_dir": "the runner gives each run its directory",
    "resume": "use --resume",
    "seed": "seeds are listed under [experiment]",
    "duration": "the budget is set under [budget]", "duration_s": "set [budget] duration",
    "max_frames": "set [budget] max_frames",
    "eval_every": "set [eval] every", "eval_every_s": "set [eval] every",
    "eval_games": "set [eval] games", "eval_nice": "set [eval] nice",
    "eval_layouts": "set [eval] layouts", "eval_also": "set [eval] also",
}
"""TrainConfig fields a spec's [train] and [variants.*] may not set, and why."""
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
FINISHED = "FINISHED"
RUN_INFO = "run.json"
PLAN = "experiment.json"


class SpecError(ValueError):
    """A spec that cannot be run as written (the message says what to change)."""


@dataclass(frozen=True)
class RunPlan:
    """One run of the experiment: a variant at a seed, in its own directory."""

    variant: str
    seed: int
    config: TrainConfig

    @property
    def name(self) -> str:
        return f"{self.variant}/seed-{self.seed}"

    @property
    def run_dir(self) -> Path:
        return Path(self.config.run_dir or "")


@dataclass(frozen=True)
class Experiment:
    """A resolved spec: variants' configs (without seed and run directory) and seeds."""

    name: str
    description: str
    seeds: tuple[int, ...]
    variants: dict[str, TrainConfig]
    processes: int | None
    allow_unequal_processes: bool
    spec_text: str = ""
    overrides: dict[str, Any] = field(default_factory=dict)
    spec_path: str = ""

    def runs(self, out: Path) -> list[RunPlan]:
        """Every run, seed by seed (all variants of seed 1 first, so a partial experiment
        already compares the variants)."""
        return [RunPlan(v, s, cfg.replace(seed=s, run_dir=str(Path(out) / v / f"seed-{s}")))
                for s in self.seeds for v, cfg in self.variants.items()]

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description, "seeds": list(self.seeds),
                "processes": self.processes,
                "allow_unequal_processes": self.allow_unequal_processes,
                "variants": {v: _planned(c.to_dict(), ("seed",))
                             for v, c in self.variants.items()},
                "overrides": self.overrides, "spec_path": self.spec_path,
                "spec": self.spec_text}


def _planned(config: Mapping[str, Any], drop: tuple[str, ...] = ()) -> dict[str, Any]:
    """A run's config as planned: without its directory (an experiment may be moved) and
    the fields each session sets for itself."""
    return {k: v for k, v in config.items() if k not in ("run_dir", "resume") + drop}


def _check_keys(table: Mapping[str, Any], allowed: tuple[str, ...], where: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise SpecError(f"unknown key{'s' if len(unknown) > 1 else ''} in [{where}]: "
                        f"{', '.join(unknown)} (known: {', '.join(allowed)})")


def _fields(table: Mapping[str, Any], where: str) -> dict[str, Any]:
    out = {}
    for key, value in table.items():
        name = key.replace("-", "_")
        if name in RESERVED:
            raise SpecError(f"[{where}] sets {key}: {RESERVED[name]}")
        if isinstance(value, dict):
            raise SpecError(f"[{where}] {key} is a table; TrainConfig fields are single "
                            f"values")
        out[name] = value
    return out


def parse_value(text: str) -> Any:
    """A ``--set`` value as TOML reads it (``4``, ``true``, ``"x"``), else the bare text."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def load_spec(path: str | Path, processes: int | None = None,
              seeds: tuple[int, ...] | None = None, duration: str | None = None,
              max_frames: int | None = None, eval_every: str | None = None,
              eval_games: int | None = None, only: tuple[str, ...] | None = None,
              settings: Mapping[str, Any] | None = None) -> Experiment:
    """Read and check a spec; the keyword arguments are the command line's overrides (they
    win over the spec; ``settings`` are TrainConfig fields applied to every variant)."""
    path = Path(path)
    try:
        text = path.read_text()
        spec = tomllib.loads(text)
    except OSError as exc:
        raise SpecError(f"cannot read {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path} is not valid TOML: {exc}") from None
    overrides = {k: v for k, v in {
        "processes": processes, "seeds": list(seeds) if seeds else None, "duration": duration,
        "max_frames": max_frames, "eval_every": eval_every, "eval_games": eval_games,
        "variants": list(only) if only else None, "set": dict(settings or {}) or None,
    }.items() if v is not None}
    _check_keys(spec, SECTIONS, "top level: sections")
    exp = spec.get("experiment", {})
    _check_keys(exp, EXPERIMENT_KEYS, "experiment")
    budget = dict(spec.get("budget", {}))
    _check_keys(budget, BUDGET_KEYS, "budget")
    ev = dict(spec.get("eval", {}))
    _check_keys(ev, EVAL_KEYS, "eval")
    base = _fields(spec.get("train", {}), "train")
    variants_in = spec.get("variants", {})
    if not isinstance(variants_in, dict) or not variants_in:
        raise SpecError(f"{path} names no variants: add [variants.NAME] tables")

    name = str(exp.get("name", path.stem))
    seeds_v = list(seeds) if seeds else exp.get("seeds", [0])
    if (not isinstance(seeds_v, list) or not seeds_v
            or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds_v)):
        raise SpecError(f"[experiment] seeds must be a non-empty list of integers, got "
                        f"{seeds_v!r}")
    if len(set(seeds_v)) != len(seeds_v):
        raise SpecError(f"[experiment] seeds repeat: {seeds_v}")
    procs = processes if processes is not None else exp.get("processes")
    if procs is not None and (isinstance(procs, bool) or not isinstance(procs, int)
                              or procs < 1):
        raise SpecError(f"processes must be a positive integer, got {procs!r}")
    allow = exp.get("allow_unequal_processes", False)
    if not isinstance(allow, bool):
        raise SpecError("[experiment] allow_unequal_processes must be true or false")

    if duration is not None:
        budget["duration"] = duration
    if max_frames is not None:
        budget["max_frames"] = max_frames
    if not budget:
        raise SpecError("[budget] needs duration (e.g. \"20m\"), max_frames, or both: a run "
                        "without a budget would never finish")
    derived: dict[str, Any] = {}
    try:
        if "duration" in budget:
            derived["duration_s"] = parse_duration(budget["duration"])
        if "max_frames" in budget:
            derived["max_frames"] = budget["max_frames"]
        every = eval_every if eval_every is not None else ev.get("every", 0)
        derived["eval_every_s"] = parse_interval(every)
    except ValueError as exc:
        raise SpecError(str(exc)) from None
    if eval_games is not None or "games" in ev:
        derived["eval_games"] = eval_games if eval_games is not None else ev["games"]
    if "nice" in ev:
        derived["eval_nice"] = ev["nice"]
    if "layouts" in ev:
        derived["eval_layouts"] = ev["layouts"]
    if "also" in ev:
        also = ev["also"]
        derived["eval_also"] = ",".join(also) if isinstance(also, list) else str(also)
    extra = {k.replace("-", "_"): v for k, v in (settings or {}).items()}
    for key in extra:
        if key in RESERVED:
            raise SpecError(f"--set {key}: {RESERVED[key]}")

    names = list(variants_in)
    if only:
        missing = [v for v in only if v not in variants_in]
        if missing:
            raise SpecError(f"no variant {', '.join(missing)} in {path} (it has "
                            f"{', '.join(names)})")
        names = [v for v in names if v in only]
    variants: dict[str, TrainConfig] = {}
    for vname in names:
        if not _NAME.match(vname):
            raise SpecError(f"variant name {vname!r} must be letters, digits, '.', '_' or "
                            f"'-' (it names a directory)")
        table = variants_in[vname]
        if not isinstance(table, dict):
            raise SpecError(f"variants.{vname} must be a table of TrainConfig fields")
        values = {**base, **_fields(table, f"variants.{vname}"), **extra}
        if procs is not None and "workers" not in values:
            demos = values.get("demonstrators", TrainConfig.demonstrators)
            if isinstance(demos, int) and demos > procs:
                raise SpecError(f"variant {vname} has {demos} demonstrators, more than the "
                                f"{procs} processes of the experiment")
            values["workers"] = procs - demos
        try:
            variants[vname] = build_config(values, derived)
        except ValueError as exc:
            raise SpecError(f"variant {vname}: {exc}") from None
    exp_obj = Experiment(name, str(exp.get("description", "")), tuple(seeds_v), variants,
                         procs, allow, text, overrides, str(path))
    check_fair(exp_obj)
    return exp_obj


def check_fair(experiment: Experiment) -> None:
    """Refuse variants with different process counts (A3C workers + demonstrators), or a
    count other than ``processes``, unless the spec allows it explicitly."""
    counts = {v: c.workers + c.demonstrators for v, c in experiment.variants.items()}
    wanted = experiment.processes
    unfair = (len(set(counts.values())) > 1
              or (wanted is not None and any(n != wanted for n in counts.values())))
    if unfair and not experiment.allow_unequal_processes:
        listed = ", ".join(f"{v} {experiment.variants[v].workers}+"
                           f"{experiment.variants[v].demonstrators}={n}"
                           for v, n in counts.items())
        raise SpecError(f"unfair comparison: variants differ in processes (workers + "
                        f"demonstrators: {listed}"
                        + (f"; the experiment has {wanted}" if wanted is not None else "")
                        + "). Give every variant the same count, or set "
                          "allow_unequal_processes = true under [experiment]")
    if all(n == 0 for n in counts.values()):
        raise SpecError("every variant has 0 workers and 0 demonstrators: nothing would train")


# -- running ----------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def code_version() -> dict[str, Any]:
    """The git commit of the code that runs, and whether its tracked files were changed.

    Read once per process, when the runner starts (`run_experiment`): the runs' processes
    fork from a server that loaded the code then, so a checkout changed while the runner
    goes on must not be recorded for its later runs."""
    root = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(root), *args], capture_output=True,
                                 text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit or "unknown", "dirty": bool(status) if status is not None
            else None}


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


def _field_defaults() -> dict[str, Any]:
    return {f.name: f.default for f in dataclasses.fields(TrainConfig)
            if f.default is not dataclasses.MISSING}


def prepare(experiment: Experiment, out: Path, resume: bool) -> list[RunPlan]:
    """Check the experiment directory against the plan before any run starts: without
    ``resume`` it must hold no experiment yet; with it (a new one starts when there is none)
    every run already there must have been planned exactly as now (variants and seeds may be
    added)."""
    out = Path(out)
    plans = experiment.runs(out)
    plan_path = out / PLAN
    if plan_path.exists() and not resume:
        raise SpecError(f"{out} already holds an experiment; --resume continues it (or choose "
                        f"another --out)")
    clashes = []
    for p in plans:
        info = _read_json(p.run_dir / RUN_INFO)
        if info is None:
            continue
        planned = _planned(p.config.to_dict())
        before = info.get("config", {})
        # A field the run's record lacks was added to TrainConfig after the run started; at
        # its default it plans the behaviour that run had (new options default to the old
        # behaviour), so it does not stop a resume.
        before = {**{k: v for k, v in _field_defaults().items() if k in planned}, **before}
        diff = sorted(k for k in set(planned) | set(before) if planned.get(k) != before.get(k))
        if diff:
            clashes.append(f"{p.name}: " + ", ".join(
                f"{k} {before.get(k)!r} -> {planned.get(k)!r}" for k in diff))
    if clashes:
        raise SpecError("the spec no longer matches runs already in " + str(out) + ":\n  "
                        + "\n  ".join(clashes) + "\n(use another --out for a changed plan)")
    out.mkdir(parents=True, exist_ok=True)
    stored = _read_json(plan_path) or {}
    record = experiment.to_dict()
    if stored:  # keep variants and seeds of earlier invocations (a subset may run now)
        record["variants"] = {**stored.get("variants", {}), **record["variants"]}
        record["seeds"] = sorted(set(stored.get("seeds", [])) | set(record["seeds"]))
        record["created"] = stored.get("created")
    record.setdefault("created", time.time())
    record["updated"] = time.time()
    _write_json(plan_path, record)
    return plans


@dataclass
class RunOutcome:
    """What one run did in this invocation."""

    plan: RunPlan
    status: str
    """``finished``, ``skipped`` (finished before), ``stopped`` (interrupted), ``failed``."""
    message: str = ""
    stop_reason: str = ""


def _trained_so_far(run_dir: Path) -> tuple[int, float, int] | None:
    """``(version, training seconds, frames)`` of the run's latest checkpoint, or None."""
    from parameter_server.checkpoint import latest_checkpoint, load_checkpoint

    ckpt_path = latest_checkpoint(run_dir / "checkpoints")
    if ckpt_path is None:
        return None
    ckpt = load_checkpoint(ckpt_path)
    counters = ckpt.counters or {}
    return ckpt.version, float(counters.get("uptime_s", 0.0)), int(counters.get("frames", 0))


def _finish(plan: RunPlan, reason: str, extra: Mapping[str, Any]) -> None:
    _write_json(plan.run_dir / FINISHED, {"reason": reason, "time": time.time(), **extra})


def _fmt_count(n: float | int | None) -> str:
    if n is None:
        return "-"
    n = float(n)
    for unit, size in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(n) >= size:
            return f"{n / size:.2f}{unit}"
    return f"{n:.0f}"


def _fmt_s(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"


def run_line(plan: RunPlan, outcome: RunOutcome, elapsed_s: float) -> str:
    """The one line printed per run: outcome, counters and the last evaluation."""
    from workers.launch.eval_loop import EVAL_FILE, read_rows

    d = plan.run_dir
    parts = [f"{plan.name}: {outcome.status}"
             + (f" ({outcome.stop_reason})" if outcome.stop_reason else "")
             + (f" in {_fmt_s(elapsed_s)}" if outcome.status != "skipped" else "")]
    last = _last_metrics(d / "metrics.csv")
    if last:
        parts.append(f"v{last.get('version', '-')}, frames "
                     f"{_fmt_count(_num(last, 'charts/frames'))}"
                     f" (a3c {_fmt_count(_num(last, 'a3c/frames'))}, demo "
                     f"{_fmt_count(_num(last, 'demonstrator/frames'))}), updates "
                     f"{_fmt_count(_num(last, 'charts/updates'))}")
    rows = read_rows(d / EVAL_FILE)
    if rows:
        v = rows[-1]["version"]
        evals = [r for r in rows if r["version"] == v]
        parts.append("eval v" + v + " " + ", ".join(
            f"{r['mode']} win {float(r['win_rate']):.0%} suicide {float(r['suicide_rate']):.0%}"
            for r in evals))
    if outcome.message:
        parts.append(outcome.message)
    return "; ".join(parts)


def _num(row: Mapping[str, str], key: str) -> float | None:
    value = row.get(key)
    try:
        return float(value) if value not in (None, "") else None
    except ValueError:
        return None


def _last_metrics(path: Path) -> dict[str, str] | None:
    import csv

    if not path.is_file():
        return None
    last = None
    with path.open(newline="") as fh:
        for row in csv.DictReader(fh):
            last = row
    return last


def run_one(plan: RunPlan, echo: Callable[[str], None], verbose: bool = False) -> RunOutcome:
    """Run (or continue) one run to its budget; see the module docstring."""
    from workers.launch.supervisor import train

    d = plan.run_dir
    if (d / FINISHED).exists():
        return RunOutcome(plan, "skipped", "finished before")
    cfg = plan.config
    try:
        done = _trained_so_far(d) if d.exists() else None
    except ValueError as exc:  # a checkpoint that cannot be read: say so, touch nothing
        return RunOutcome(plan, "failed", str(exc), "error")
    if done is None and d.exists():
        # No checkpoint: nothing to continue from, and a partial eval.csv or episodes.csv
        # would mix two starts. Begin again.
        shutil.rmtree(d)
    session = cfg
    resumed_from = None
    if done is not None:
        version, trained_s, frames = done
        resumed_from = version
        left = None if cfg.duration_s is None else cfg.duration_s - trained_s
        if (left is not None and left < 1.0) or (cfg.max_frames is not None
                                                 and frames >= cfg.max_frames):
            # The budget was spent but the run stopped before it was marked: evaluate the
            # final checkpoint (if it was not yet) and mark it.
            if cfg.eval_every_s > 0:
                from workers.launch.eval_loop import final_evaluation
                final_evaluation(cfg, d, log=lambda line: None)
            _finish(plan, "budget", {"version": version, "frames": frames,
                                     "trained_s": trained_s})
            return RunOutcome(plan, "finished", "budget already spent", "budget")
        session = cfg.replace(resume=str(d), duration_s=left)
    d.mkdir(parents=True, exist_ok=True)
    info = _read_json(d / RUN_INFO) or {"variant": plan.variant, "seed": plan.seed,
                                        "config": _planned(cfg.to_dict()), "sessions": []}
    entry = {"started": time.time(), **code_version(), "resumed_from_version": resumed_from,
             "duration_s": session.duration_s}
    info["sessions"].append(entry)
    _write_json(d / RUN_INFO, info)
    log_fh = (d / "train.log").open("a", buffering=1)

    def log(line: str) -> None:
        log_fh.write(line + "\n")
        if verbose:
            echo(f"  {plan.name}: {line}")

    try:
        summary = train(session, echo=log)
        reason = summary.stop_reason
        entry.update(stop_reason=reason, elapsed_s=summary.elapsed_s)
    except (RuntimeError, ValueError) as exc:
        # A run that cannot start (its init_from seed missing) fails alone; the rest go on.
        log(f"failed: {exc}")
        entry.update(stop_reason="error", error=str(exc))
        return RunOutcome(plan, "failed", str(exc), "error")
    finally:
        log_fh.close()
        _write_json(d / RUN_INFO, info)
    if reason in ("duration", "max_frames"):
        final = summary.final_stats or {}
        _finish(plan, reason, {"version": final.get("version"), "frames": final.get("frames"),
                               "elapsed_s": summary.elapsed_s})
        return RunOutcome(plan, "finished", "", reason)
    return RunOutcome(plan, "stopped", "", reason)


def run_experiment(experiment: Experiment, out: Path, resume: bool = False,
                   echo: Callable[[str], None] = print, verbose: bool = False,
                   progress: bool = False) -> list[RunOutcome]:
    """Every run of ``experiment`` in ``out``, one after another. Stops after a run that
    was interrupted (Ctrl-C / SIGTERM); a failed run does not stop the others. ``progress``
    adds `experiments.progress.Progress` over the runs still to do on stderr (a bar on a terminal,
    else a line with the time left after a run, at most every 10 s)."""
    code_version()  # the code this runner loaded, for every run it starts
    with _runner_lock(Path(out)):
        return _run_all(experiment, Path(out), resume, echo, verbose, progress)


LOCK = ".runner.lock"


@contextlib.contextmanager
def _runner_lock(out: Path) -> Iterator[None]:
    """One runner per experiment directory: a second one (started again by mistake while the
    first runs in the background) is refused instead of resuming the same runs beside it."""
    out.mkdir(parents=True, exist_ok=True)
    fh = (out / LOCK).open("a+")
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            raise SpecError(f"another runner (pid {holder}) is using {out}; wait for it or "
                            f"stop it (kill -TERM {holder})") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        yield
    finally:
        fh.close()  # closing releases the lock


def _write_summary(out: Path, echo: Callable[[str], None]) -> None:
    """``EXP/summary.txt`` and ``summary.json`` as `pi-a3c summarize` prints them, after every
    run, so a background experiment can be read as it goes."""
    from .summary import format_summary, summarize

    try:
        summary = summarize(out)
        _write_json(out / "summary.json", summary)
        (out / "summary.txt").write_text(format_summary(summary) + "\n")
    except (OSError, ValueError, KeyError) as exc:  # a summary must never stop the runs
        echo(f"could not write the summary: {exc}")


def _run_all(experiment: Experiment, out: Path, resume: bool, echo: Callable[[str], None],
             verbose: bool, progress: bool) -> list[RunOutcome]:
    from experiments.progress import Progress

    plans = prepare(experiment, out, resume)
    budget = []
    some = plans[0].config
    if some.duration_s is not None:
        budget.append(_fmt_s(some.duration_s))
    if some.max_frames is not None:
        budget.append(f"{_fmt_count(some.max_frames)} frames")
    echo(f"experiment {experiment.name}: {len(experiment.variants)} variants x "
         f"{len(experiment.seeds)} seeds = {len(plans)} runs of {' or '.join(budget)} each, "
         f"{some.workers + some.demonstrators} processes per run; {out}")
    outcomes: list[RunOutcome] = []
    to_do = sum(not (p.run_dir / FINISHED).exists() for p in plans)
    with Progress(to_do, "runs", enabled=progress) as bar:
        for i, plan in enumerate(plans, 1):
            start = time.monotonic()
            try:
                outcome = run_one(plan, echo, verbose)
            except KeyboardInterrupt:
                outcome = RunOutcome(plan, "stopped", "", "interrupted")
            outcomes.append(outcome)
            echo(f"[{i}/{len(plans)}] " + run_line(plan, outcome, time.monotonic() - start))
            if outcome.status == "stopped":
                echo(f"stopped; continue with: pi-a3c experiment "
                     f"{experiment.spec_path or 'SPEC'} --out {out} --resume")
                break
            if outcome.status != "skipped":
                bar.advance()
                _write_summary(out, echo)
    failed = [o for o in outcomes if o.status == "failed"]
    if failed:
        echo(f"{len(failed)} run(s) failed (see their train.log and logs/); --resume retries "
             f"them")
    return outcomes


def experiment_from_dir(out: Path) -> dict[str, Any] | None:
    """The stored plan of an experiment directory (None when it has none)."""
    return _read_json(Path(out) / PLAN)


__all__ = ["Experiment", "RunPlan", "RunOutcome", "SpecError", "load_spec", "check_fair",
           "prepare", "run_one", "run_experiment", "parse_value", "code_version",
           "experiment_from_dir", "FINISHED", "RUN_INFO", "PLAN"]
