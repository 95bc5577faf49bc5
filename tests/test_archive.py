"""`pi-a3c archive`: an experiment's records kept without its checkpoints, summarized and
plotted from the archive as from the experiment itself, merged across sessions.

The experiment is a real one: the tiny spec of tests/test_experiment.py (two variants, two
seeds, seconds of budget) run through the CLI."""
from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from cli import main
from experiments.archive import archive_experiment
from experiments.summary import summarize
from tests.test_experiment import TINY, _spec


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("archived")
    out = tmp / "out"
    result = CliRunner().invoke(main, ["experiment", str(_spec(tmp, TINY.format(duration="4s"))),
                                       "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


def _without_directory(summary: dict) -> dict:
    return {k: v for k, v in json.loads(json.dumps(summary)).items() if k != "directory"}


def test_the_archive_summarizes_as_the_experiment_and_holds_no_checkpoint(experiment, tmp_path):
    dest = tmp_path / "kept"
    cli = CliRunner().invoke(main, ["archive", str(experiment), str(dest)])
    assert cli.exit_code == 0, cli.output
    assert "4 runs" in cli.output
    assert _without_directory(summarize(dest)) == _without_directory(summarize(experiment))
    files = {p.relative_to(dest).as_posix() for p in dest.rglob("*") if p.is_file()}
    assert "experiment.json" in files
    for run in ("a3c/seed-1", "pi-a3c/seed-2"):
        assert {f"{run}/episodes.csv.gz", f"{run}/eval.csv.gz", f"{run}/metrics.csv.gz",
                f"{run}/run.json", f"{run}/FINISHED", f"{run}/config.json"} <= files
        original = (experiment / run / "episodes.csv").read_bytes()
        assert gzip.decompress((dest / run / "episodes.csv.gz").read_bytes()) == original
    assert not [f for f in files if f.endswith(".pt") or f.endswith("server.json")
                or "checkpoints" in f], files
    # The same records archived again give the same bytes (no timestamp in the gzip header).
    before = {f: (dest / f).read_bytes() for f in files}
    archive_experiment(experiment, dest)
    assert {f: (dest / f).read_bytes() for f in files} == before


def test_sessions_archived_one_after_another_make_one_experiment(experiment, tmp_path):
    first = tmp_path / "first-session"
    shutil.copytree(experiment, first)
    for variant in ("a3c", "pi-a3c"):
        shutil.rmtree(first / variant / "seed-2")
    dest = tmp_path / "kept"
    done = archive_experiment(first, dest)
    assert done.runs == ["a3c/seed-1", "pi-a3c/seed-1"]
    assert summarize(dest)["variants"]["a3c"]["seeds"] == [1]
    second = tmp_path / "second-session"
    shutil.copytree(experiment, second)
    for variant in ("a3c", "pi-a3c"):
        shutil.rmtree(second / variant / "seed-1")
    archive_experiment(second, dest)
    assert _without_directory(summarize(dest)) == _without_directory(summarize(experiment))


def test_an_unfinished_run_is_skipped_unless_asked_for(experiment, tmp_path):
    copy = tmp_path / "going"
    shutil.copytree(experiment, copy)
    (copy / "pi-a3c" / "seed-2" / "FINISHED").unlink()
    cli = CliRunner().invoke(main, ["archive", str(copy), str(tmp_path / "a")])
    assert cli.exit_code == 0, cli.output
    assert "skipped pi-a3c/seed-2 (unfinished" in cli.output and "3 runs" in cli.output
    assert not (tmp_path / "a" / "pi-a3c" / "seed-2").exists()
    done = archive_experiment(copy, tmp_path / "b", unfinished=True)
    assert "pi-a3c/seed-2" in done.runs
    assert summarize(tmp_path / "b")["variants"]["pi-a3c"]["finished"] == 1


def test_a_plain_csv_beside_its_archive_is_replaced(experiment, tmp_path):
    dest = tmp_path / "kept"
    run = dest / "a3c" / "seed-1"
    run.mkdir(parents=True)
    (run / "eval.csv").write_text("stale\n")
    archive_experiment(experiment, dest)
    assert not (run / "eval.csv").exists() and (run / "eval.csv.gz").is_file()


def test_a_damaged_archive_is_refused_with_the_file_named(experiment, tmp_path):
    dest = tmp_path / "kept"
    archive_experiment(experiment, dest)
    damaged = dest / "a3c" / "seed-1" / "eval.csv.gz"
    damaged.write_bytes(damaged.read_bytes()[:20])  # cut short, as by a full disk
    cli = CliRunner().invoke(main, ["summarize", str(dest)])
    assert cli.exit_code != 0 and "eval.csv.gz is not a readable gzipped CSV" in cli.output
    assert "Traceback" not in cli.output


@pytest.mark.parametrize("args, message", [
    (["nowhere-at-all", "x"], "does not exist"),
])
def test_bad_arguments_are_refused_with_the_reason(args, message):
    cli = CliRunner().invoke(main, ["archive", *args])
    assert cli.exit_code != 0 and message in cli.output


def test_a_directory_without_runs_and_the_experiment_itself_are_refused(experiment, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    cli = CliRunner().invoke(main, ["archive", str(empty), str(tmp_path / "x")])
    assert cli.exit_code != 0 and "holds no runs" in cli.output
    same = CliRunner().invoke(main, ["archive", str(experiment), str(experiment)])
    assert same.exit_code != 0 and "another directory" in same.output
    with pytest.raises(FileNotFoundError, match="not a run directory"):
        from experiments.archive import archive_run
        archive_run(empty, tmp_path / "y")
