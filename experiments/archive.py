"""Keeping an experiment's records after its machine is gone (``pi-a3c archive``).

An experiment directory holds, per run, checkpoints of several MB each and the CSV files
that ``summarize`` and ``plot`` read. The checkpoints stay where they are; the records are
copied into a directory of the same shape (``<variant>/seed-<S>/``), the large CSVs
gzipped, so that a run made on a machine that does not last can be summarized and plotted
again later, beside runs made elsewhere: archive every session's runs into one directory
and ``pi-a3c summarize`` it as one experiment. `experiments.results` reads a
``<name>.csv.gz`` where ``<name>.csv`` is missing.

Left out on purpose: checkpoints (too large to keep with the code; ``analyze policy`` needs
them, so analyse before archiving), ``server.json`` (it may hold key paths and endpoints of
the machine that ran it) and the runner's lock.
"""
from __future__ import annotations

import gzip
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from experiments.results import SEED_DIR

GZIPPED = ("episodes.csv", "metrics.csv", "eval.csv")
"""Copied as ``<name>.gz``: the records ``summarize`` and ``plot`` read."""
COPIED = ("config.json", "run.json", "FINISHED", "train.log")
"""Copied as they are: what the run was and how it ended."""
LOG_SUFFIX = ".log"
"""Every ``logs/*.log`` is copied too (the processes' own lines, small)."""


@dataclass
class Archived:
    """What one ``archive_experiment`` call copied."""

    runs: list[str]
    skipped: list[str]
    bytes_in: int
    bytes_out: int


def _gzip_into(src: Path, dst: Path) -> None:
    # mtime=0: the same records give the same bytes, so re-archiving changes nothing in git.
    with src.open("rb") as fin, dst.open("wb") as raw, \
            gzip.GzipFile(fileobj=raw, mode="wb", compresslevel=9, mtime=0,
                          filename="") as fout:
        shutil.copyfileobj(fin, fout)


def archive_run(run_dir: Path, dest: Path) -> tuple[int, int]:
    """Copy one run's records into ``dest`` (created); returns bytes read and written."""
    run_dir, dest = Path(run_dir), Path(dest)
    if not (run_dir / "run.json").is_file() and not (run_dir / "metrics.csv").is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no run.json, no metrics.csv)")
    dest.mkdir(parents=True, exist_ok=True)
    read = written = 0
    for name in GZIPPED:
        src = run_dir / name
        if src.is_file():
            _gzip_into(src, dest / (name + ".gz"))
            stale = dest / name
            if stale.exists():
                stale.unlink()  # an older plain copy would shadow the new gzipped one
            read += src.stat().st_size
            written += (dest / (name + ".gz")).stat().st_size
    copies = [run_dir / n for n in COPIED]
    logs = run_dir / "logs"
    if logs.is_dir():
        copies += sorted(p for p in logs.iterdir() if p.suffix == LOG_SUFFIX and p.is_file())
    for src in copies:
        if src.is_file():
            target = dest / src.relative_to(run_dir)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, target)
            read += src.stat().st_size
            written += target.stat().st_size
    return read, written


def archive_experiment(exp_dir: Path, dest: Path, unfinished: bool = False) -> Archived:
    """Archive every run of ``exp_dir`` into ``dest``: finished runs only unless
    ``unfinished``. A run already in ``dest`` is replaced by this one; other runs in
    ``dest`` (other seeds, other sessions) are kept. ``dest``'s ``experiment.json`` is
    written when it has none, so the variants keep the spec's order."""
    exp_dir, dest = Path(exp_dir), Path(dest)
    if not exp_dir.is_dir():
        raise FileNotFoundError(f"no experiment directory {exp_dir}")
    if exp_dir.resolve() == dest.resolve():
        raise ValueError("the archive must be another directory than the experiment")
    runs: list[str] = []
    skipped: list[str] = []
    bytes_in = bytes_out = 0
    for vdir in sorted(p for p in exp_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
        for sdir in sorted(vdir.iterdir()):
            if not (SEED_DIR.match(sdir.name) and sdir.is_dir()):
                continue
            name = f"{vdir.name}/{sdir.name}"
            if not unfinished and not (sdir / "FINISHED").exists():
                skipped.append(name)
                continue
            target = dest / vdir.name / sdir.name
            if target.exists():
                shutil.rmtree(target)
            r, w = archive_run(sdir, target)
            runs.append(name)
            bytes_in += r
            bytes_out += w
    if not runs and not skipped:
        raise FileNotFoundError(f"{exp_dir} holds no runs (<variant>/seed-<S>/ directories)")
    plan = exp_dir / "experiment.json"
    if runs and plan.is_file() and not (dest / "experiment.json").exists():
        json.loads(plan.read_text())  # refuse to copy a broken plan
        shutil.copyfile(plan, dest / "experiment.json")
    return Archived(runs, skipped, bytes_in, bytes_out)
