"""The experiment runner, its specs, and the plots and summaries of an experiment directory.

End to end: a tiny spec (two variants, two seeds, seconds of budget) runs through the CLI as
real training runs, then resumes (skipping everything), and its summary is checked against
numbers recomputed here from the runs' CSV files, and its plot is written. A resumed run
continues from its checkpoint with what is left of its budget. Unfair and malformed specs are
refused before anything starts. Plots and summaries are also checked on a hand-made
experiment directory whose curves and numbers are known exactly."""
from __future__ import annotations

import csv
import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cli import main
from parameter_server.client import ServerTimeout, read_stats
from workers.launch.eval_loop import append_rows, counters_of, eval_rows
from workers.evaluate import EvalResult
from experiments.runner import (FINISHED, RUN_INFO, SpecError, load_spec, prepare, run_experiment,
                                run_one)
from experiments.summary import format_summary, summarize

ROOT = Path(__file__).resolve().parents[1]

TINY = """
[experiment]
name = "tiny"
seeds = [1, 2]
processes = 2

[budget]
duration = "{duration}"

[eval]
every = "1s"
games = 1

[train]
t_max = 10
rollouts = 8
depth = 5
checkpoint_every_s = 600
progress_every_s = 2
timeout_s = 5

[variants.a3c]
demonstrators = 0

[variants.pi-a3c]
demonstrators = 1
"""


def _spec(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def tiny_experiment(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("exp")
    spec = _spec(tmp, TINY.format(duration="5s"))
    out = tmp / "out"
    result = CliRunner().invoke(main, ["experiment", str(spec), "--out", str(out)])
    return spec, out, result


def test_a_tiny_experiment_runs_end_to_end(tiny_experiment):
    spec, out, result = tiny_experiment
    assert result.exit_code == 0, result.output
    lines = [ln for ln in result.output.splitlines() if re.match(r"\[\d/4\] ", ln)]
    assert [ln.split()[1] for ln in lines] == ["a3c/seed-1:", "pi-a3c/seed-1:", "a3c/seed-2:",
                                              "pi-a3c/seed-2:"], result.output
    assert all("finished (duration)" in ln for ln in lines)
    plan = json.loads((out / "experiment.json").read_text())
    assert list(plan["variants"]) == ["a3c", "pi-a3c"] and plan["seeds"] == [1, 2]
    for variant, (workers, demos) in {"a3c": (2, 0), "pi-a3c": (1, 1)}.items():
        for seed in (1, 2):
            d = out / variant / f"seed-{seed}"
            assert json.loads((d / FINISHED).read_text())["reason"] == "duration"
            info = json.loads((d / RUN_INFO).read_text())
            assert (info["config"]["workers"], info["config"]["demonstrators"]) == (workers,
                                                                                  demos)
            assert info["config"]["duration_s"] == 5.0 and info["config"]["eval_games"] == 1
            session = info["sessions"][0]
            assert re.fullmatch(r"[0-9a-f]{40}|unknown", session["commit"])
            assert session["stop_reason"] == "duration"
            assert json.loads((d / "config.json").read_text())["seed"] == seed
            rows = _csv(d / "eval.csv")
            # The final checkpoint was evaluated: by the final evaluation (its rows marked),
            # or already by the periodic evaluator when no update came after its last round
            # (a busy machine), which the final evaluation then leaves as it is.
            from parameter_server.checkpoint import load_checkpoint
            final_version = load_checkpoint(d).version
            assert rows and int(rows[-1]["version"]) == final_version, rows[-1]

    # Resuming a finished experiment skips every run, and starts nothing.
    again = CliRunner().invoke(main, ["experiment", str(spec), "--out", str(out), "--resume"])
    assert again.exit_code == 0, again.output
    assert again.output.count("skipped") == 4
    # Without --resume the directory is refused, and so is a changed plan with it.
    refused = CliRunner().invoke(main, ["experiment", str(spec), "--out", str(out)])
    assert refused.exit_code != 0 and "--resume" in refused.output
    changed = CliRunner().invoke(main, ["experiment", str(spec), "--out", str(out), "--resume",
                                        "--duration", "9s"])
    assert changed.exit_code != 0 and "duration_s 5.0 -> 9.0" in changed.output


def test_a_run_recorded_before_a_field_existed_resumes_at_its_default(tiny_experiment,
                                                                      tmp_path):
    spec, out, result = tiny_experiment
    assert result.exit_code == 0, result.output
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    for info_path in copy.glob("*/seed-*/" + RUN_INFO):  # as written before train_layouts
        info = json.loads(info_path.read_text())
        del info["config"]["train_layouts"]
        info_path.write_text(json.dumps(info))
    again = CliRunner().invoke(main, ["experiment", str(spec), "--out", str(copy), "--resume"])
    assert again.exit_code == 0, again.output
    assert again.output.count("skipped") == 4
    changed = CliRunner().invoke(main, ["experiment", str(spec), "--out", str(copy), "--resume",
                                        "--set", "train_layouts=\"stratified\""])
    assert changed.exit_code != 0
    assert "train_layouts 'natural' -> 'stratified'" in changed.output, changed.output


def _last(rows, key):
    return float(rows[-1][key])


def test_the_summary_matches_the_csv_files(tiny_experiment):
    _, out, result = tiny_experiment
    assert result.exit_code == 0, result.output
    cli = CliRunner().invoke(main, ["summarize", str(out), "--json"])
    assert cli.exit_code == 0, cli.output
    summary = json.loads(cli.output)
    assert summary == json.loads(json.dumps(summarize(out)))
    # The runner left the same summary in the directory after its last run.
    assert json.loads((out / "summary.json").read_text()) == summary
    assert "evaluation, greedy policy" in (out / "summary.txt").read_text()
    for variant in ("a3c", "pi-a3c"):
        s = summary["variants"][variant]
        dirs = [out / variant / f"seed-{seed}" for seed in (1, 2)]
        metrics = [_csv(d / "metrics.csv") for d in dirs]
        frames = [_last(m, "charts/frames") for m in metrics]
        assert s["frames"]["values"] == frames
        assert s["frames"]["mean"] == pytest.approx(np.mean(frames))
        assert s["frames"]["std"] == pytest.approx(np.std(frames))
        assert s["updates"]["values"] == [_last(m, "charts/updates") for m in metrics]
        episodes = [[r for r in _csv(d / "episodes.csv") if r["role"] == "a3c"] for d in dirs]
        suicide = [np.mean([r["suicide"] == "1" for r in eps]) for eps in episodes if eps]
        assert s["training_suicide_rate"]["values"] == pytest.approx(suicide)
        for mode in ("greedy", "sampled"):
            rows = [sorted((r for r in _csv(d / "eval.csv") if r["mode"] == mode),
                           key=lambda r: int(r["version"])) for d in dirs]
            m = s["eval"][mode]
            assert m["final_win_rate"]["values"] == [float(r[-1]["win_rate"]) for r in rows]
            assert m["best_win_rate"]["values"] == [max(float(x["win_rate"]) for x in r)
                                                    for r in rows]
            assert m["final_suicide_rate"]["values"] == [float(r[-1]["suicide_rate"])
                                                         for r in rows]
            for key, t in (("20%", 0.2), ("50%", 0.5), ("80%", 0.8)):
                hits = [next((float(x["time_s"]) for x in r if float(x["win_rate"]) >= t),
                             None) for r in rows]
                assert m["reach"][key]["reached"] == sum(h is not None for h in hits)
                assert m["reach"][key]["time_s"]["values"] == [h for h in hits
                                                               if h is not None]
    text = CliRunner().invoke(main, ["summarize", str(out)])
    assert text.exit_code == 0 and "a3c" in text.output and "evaluation, greedy" in text.output


def test_the_plot_of_a_real_experiment_is_written(tiny_experiment, tmp_path):
    pytest.importorskip("matplotlib")
    _, out, result = tiny_experiment
    assert result.exit_code == 0, result.output
    png = tmp_path / "fig.png"
    cli = CliRunner().invoke(main, ["plot", str(out), "--metric", "suicide", "--x", "frames",
                                    "--window", "10", "--out", str(png)])
    assert cli.exit_code == 0, cli.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _version(run_dir: Path) -> int | None:
    try:
        endpoint = json.loads((run_dir / "server.json").read_text())["stats_endpoint"]
        return read_stats(endpoint, timeout_s=2.0)["version"]
    except (OSError, ValueError, KeyError, ServerTimeout):
        return None


@pytest.mark.slow  # a real 45 s run, killed and resumed: about a minute on 2 cores
def test_a_stopped_experiment_resumes_from_its_checkpoint_with_the_budget_left(tmp_path):
    # A budget well above a cold start (numba kernels compiled after a change to them take
    # a while, and the server's clock runs meanwhile), so that the stop comes inside it.
    spec = _spec(tmp_path, TINY.format(duration="45s"))
    out = tmp_path / "out"
    run_dir = out / "a3c" / "seed-3"
    args = [sys.executable, "-m", "cli", "experiment", str(spec), "--out", str(out),
            "--variants", "a3c", "--seeds", "3"]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        deadline = time.monotonic() + 60
        while (_version(run_dir) or 0) < 1:  # training, and well inside its budget
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "the run did not start training"
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)  # as `kill` of a runner in the background
        output, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 130, output
    assert "stopped (signal)" in output and "--resume" in output
    assert not (run_dir / FINISHED).exists()
    assert json.loads((run_dir / "stopped.json").read_text())["reason"] == "signal"

    # --resume alone: the overrides it was started with (one variant, seed 3) still apply.
    again = CliRunner().invoke(main, ["experiment", str(spec), "--out", str(out), "--resume"])
    assert again.exit_code == 0, again.output
    assert "[1/1] a3c/seed-3: finished (duration)" in again.output
    info = json.loads((run_dir / RUN_INFO).read_text())
    first, second = info["sessions"]
    assert first["stop_reason"] == "signal" and first["resumed_from_version"] is None
    assert second["stop_reason"] == "duration" and second["resumed_from_version"] >= 0
    assert 0 < second["duration_s"] < 45.0  # the budget minus the training time done
    assert json.loads((run_dir / "config.json").read_text())["resume"] == str(run_dir)
    uptimes = [float(r["total_uptime_s"]) for r in _csv(run_dir / "metrics.csv")]
    assert uptimes == sorted(uptimes)  # the second session's clock goes on from the first's
    versions = [int(r["version"]) for r in _csv(run_dir / "eval.csv")]
    assert versions == sorted(versions)
    (plan,) = load_spec(spec, seeds=(3,), only=("a3c",)).runs(out)
    assert run_one(plan, print).status == "skipped"


@pytest.mark.slow
def test_an_experiment_killed_outright_resumes_from_its_last_checkpoint(tmp_path):
    # As when a session ends and takes every process with it: SIGKILL to the runner's
    # whole process group (runner, server, workers, evaluator), no chance to checkpoint or
    # mark anything. --resume continues the run from its last periodic checkpoint with the
    # budget left, and its eval.csv keeps only rows up to the version it resumed from.
    import os

    spec = _spec(tmp_path, TINY.format(duration="45s"))
    out = tmp_path / "out"
    run_dir = out / "a3c" / "seed-3"
    args = [sys.executable, "-m", "cli", "experiment", str(spec), "--out", str(out),
            "--variants", "a3c", "--seeds", "3", "--set", "checkpoint_every_s=2"]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        while not list((run_dir / "checkpoints").glob("*.pt")) or (_version(run_dir) or 0) < 1:
            assert proc.poll() is None, "the runner ended before it was killed"
            assert time.monotonic() < deadline, "no checkpoint within 90 s"
            time.sleep(0.2)
        time.sleep(3)  # a later checkpoint, and eval rows past it perhaps
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    time.sleep(1)  # let the orphaned workers notice their supervisor is gone
    assert not (run_dir / FINISHED).exists()
    killed = json.loads((run_dir / RUN_INFO).read_text())["sessions"][0]
    assert "stop_reason" not in killed  # nothing was written at the end: there was no end

    again = CliRunner().invoke(main, ["experiment", str(spec), "--out", str(out), "--resume"])
    assert again.exit_code == 0, again.output
    assert "[1/1] a3c/seed-3: finished (duration)" in again.output
    first, second = json.loads((run_dir / RUN_INFO).read_text())["sessions"]
    assert second["stop_reason"] == "duration" and second["resumed_from_version"] >= 1
    assert 0 < second["duration_s"] < 45.0
    rows = _csv(run_dir / "eval.csv")
    versions = [int(r["version"]) for r in rows]
    assert versions == sorted(versions) and any(r["final"] == "1" for r in rows)


def test_resume_starts_an_experiment_that_is_not_there_yet(tmp_path):
    exp = load_spec(_spec(tmp_path, TINY.format(duration="1m")))
    plans = prepare(exp, tmp_path / "new", resume=True)
    assert len(plans) == 4 and (tmp_path / "new" / "experiment.json").is_file()
    with pytest.raises(SpecError, match="--resume"):
        prepare(exp, tmp_path / "new", resume=False)


def test_a_second_runner_on_the_same_directory_is_refused(tmp_path):
    import fcntl

    exp = load_spec(_spec(tmp_path, TINY.format(duration="1m")))
    out = tmp_path / "out"
    out.mkdir()
    with (out / ".runner.lock").open("a+") as held:  # as a runner in the background holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.write("4242\n")
        held.flush()
        with pytest.raises(SpecError, match=r"another runner \(pid 4242\)"):
            run_experiment(exp, out, resume=True, echo=lambda line: None)
    assert not (out / "experiment.json").exists()  # refused before anything was planned


@pytest.mark.parametrize("command", ["experiment", "plot", "summarize"])
def test_help(command):
    result = CliRunner().invoke(main, [command, "--help"])
    assert result.exit_code == 0 and "Usage" in result.output


def test_an_unfair_spec_is_refused_unless_allowed(tmp_path):
    unfair = """
[experiment]
seeds = [1]
[budget]
duration = "1m"
[variants.a3c]
workers = 2
demonstrators = 0
[variants.pi]
workers = 2
demonstrators = 1
"""
    spec = _spec(tmp_path, unfair)
    with pytest.raises(SpecError, match=r"unfair comparison.*a3c 2\+0=2, pi 2\+1=3"):
        load_spec(spec)
    cli = CliRunner().invoke(main, ["experiment", str(spec), "--out", str(tmp_path / "o")])
    assert cli.exit_code != 0 and "unfair comparison" in cli.output
    assert not (tmp_path / "o").exists()  # refused before anything was made
    allowed = _spec(tmp_path, unfair.replace("seeds = [1]",
                                             "seeds = [1]\nallow_unequal_processes = true"),
                    "allowed.toml")
    assert set(load_spec(allowed).variants) == {"a3c", "pi"}
    # With a process count, workers follow from it; an explicit count that breaks it is
    # refused, and so are more demonstrators than processes.
    fixed = _spec(tmp_path, unfair.replace("seeds = [1]", "seeds = [1]\nprocesses = 3")
                  .replace("workers = 2\n", ""), "fixed.toml")
    exp = load_spec(fixed)
    assert [(c.workers, c.demonstrators) for c in exp.variants.values()] == [(3, 0), (2, 1)]
    assert [(c.workers, c.demonstrators) for c in
            load_spec(fixed, processes=8).variants.values()] == [(8, 0), (7, 1)]
    many = _spec(tmp_path, "[experiment]\nprocesses = 2\n[budget]\nduration = '1m'\n"
                 "[variants.six]\ndemonstrators = 6\n", "many.toml")
    with pytest.raises(SpecError, match="6 demonstrators, more than the 2 processes"):
        load_spec(many)
    assert load_spec(many, processes=8).variants["six"].workers == 2
    broken = _spec(tmp_path, unfair.replace("seeds = [1]", "seeds = [1]\nprocesses = 2"),
                   "broken.toml")
    with pytest.raises(SpecError, match="the experiment has 2"):
        load_spec(broken)


@pytest.mark.parametrize("text, match", [
    ("[budget]\nduration = '1m'\n", "no variants"),
    ("[variants.a]\nworkers = 1\n", r"\[budget\] needs duration"),
    ("[budget]\nduration = '1m'\n[variants.a]\nseed = 3\n", "seeds are listed"),
    ("[budget]\nduration = '1m'\n[variants.a]\nduration = '2m'\n", r"\[budget\]"),
    ("[budget]\nduration = '1m'\n[variants.a]\nworkerz = 1\n", "unknown training option"),
    ("[budget]\nduration = '1m'\n[variants.a]\nworkers = 'two'\n", "integer"),
    ("[budget]\nduration = '1m'\n[variants.'a b']\nworkers = 1\n", "variant name"),
    ("[budget]\nduration = '1m'\n[evaluation]\n[variants.a]\n", "unknown key"),
    ("[budget]\nlength = '1m'\n[variants.a]\n", r"unknown key in \[budget\]"),
    ("[experiment]\nseeds = []\n[budget]\nduration = '1m'\n[variants.a]\n", "seeds"),
    ("[budget]\nduration = 'soon'\n[variants.a]\n", "not a duration"),
    ("not toml [", "not valid TOML"),
])
def test_malformed_specs_are_refused_with_the_reason(tmp_path, text, match):
    with pytest.raises(SpecError, match=match):
        load_spec(_spec(tmp_path, text))


def test_set_and_dry_run(tmp_path):
    spec = _spec(tmp_path, TINY.format(duration="1m"))
    cli = CliRunner().invoke(main, ["experiment", str(spec), "--out", str(tmp_path / "o"),
                                    "--dry-run", "--set", "entropy_coef=0.05", "--seeds", "7"])
    assert cli.exit_code == 0, cli.output
    lines = cli.output.strip().splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["a3c/seed-7", "pi-a3c/seed-7"]
    assert all('"entropy_coef": 0.05' in ln and '"seed": 7' in ln for ln in lines)
    assert not (tmp_path / "o").exists()


# -- a hand-made experiment directory: known curves, known numbers ----------------------------

T0 = 1_700_000_000.0
EVAL_WINS = {1: [0.0, 0.25, 0.5, 1.0], 2: [0.0, 0.0, 0.25, 0.5]}
EVAL_TIMES = [0.0, 20.0, 40.0, 60.0]


def _write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _hand_made(tmp_path: Path, filtered: tuple[str, ...] = ()) -> Path:
    """Variants a3c and pi (A3C episodes: seed 1 wins them all, seed 2 none) and demo-only
    (no A3C episodes); every run has the same evaluation rows per seed. ``filtered``: the
    a3c variant's runs also evaluate these action-filter modes (win rate 1 - w)."""
    exp = tmp_path / "hand"
    variants = ["pi", "a3c", "demo-only"]
    exp.mkdir()
    (exp / "experiment.json").write_text(json.dumps(
        {"name": "hand-made", "variants": {v: {} for v in variants}}))
    for v in variants:
        for seed in (1, 2):
            d = exp / v / f"seed-{seed}"
            d.mkdir(parents=True)
            if seed == 1:
                (d / FINISHED).write_text("{}")
            _write_csv(d / "metrics.csv", [
                {"time": T0 + 10 * k, "uptime_s": 10 * k, "total_uptime_s": 10 * k,
                 "version": 100 * k, "charts/frames": 1000 * k, "charts/updates": 100 * k,
                 "a3c/frames": 600 * k, "a3c/accepted": 60 * k,
                 "demonstrator/frames": 400 * k, "demonstrator/accepted": 40 * k}
                for k in range(1, 7)])
            episodes = [] if v == "demo-only" else [
                {"time": T0 + t, "version": t, "role": "a3c", "worker_id": "a3c-0",
                 "reward": 1.0 if seed == 1 else -1.0, "length": 30,
                 "result": "win" if seed == 1 else "loss", "suicide": int(seed == 2),
                 "frames": 30} for t in range(1, 61)]
            episodes.append({"time": T0 + 5, "version": 5, "role": "demonstrator",
                             "worker_id": "demo-0", "reward": -1.0, "length": 800,
                             "result": "tie", "suicide": 0, "frames": 800})
            _write_csv(d / "episodes.csv", episodes)
            for i, (t, w) in enumerate(zip(EVAL_TIMES, EVAL_WINS[seed])):
                counters = counters_of({"total_uptime_s": t, "frames": 1000 * t,
                                        "updates": 10 * t,
                                        "roles": {"a3c": {"frames": 600 * t}}})
                results = [EvalResult(mode, 4, int(4 * w), 4 - int(4 * w), 0,
                                      int(4 * (1 - w)), 50.0, 2 * w - 1)
                           for mode in ("greedy", "sampled")]
                if v == "a3c":
                    results += [EvalResult(mode, 4, 4 - int(4 * w), int(4 * w), 0, 0, 50.0,
                                           1 - 2 * w) for mode in filtered]
                append_rows(d / "eval.csv", eval_rows(10 * i, counters, results, 0, 0.1))
    return exp


def test_the_figure_has_one_line_and_one_band_per_variant_with_data(tmp_path):
    pytest.importorskip("matplotlib")
    from matplotlib.collections import PolyCollection

    from experiments.plots import experiment_figure
    fig = experiment_figure(_hand_made(tmp_path), "win", "time", window=10)
    training, greedy, sampled = fig.axes
    # demo-only has no A3C training episodes: two lines there, three in the evaluations.
    for ax, n in ((training, 2), (greedy, 3), (sampled, 3)):
        assert len(ax.get_lines()) == n
        assert len([c for c in ax.collections if isinstance(c, PolyCollection)]) == n
    assert [ln.get_label() for ln in greedy.get_lines()] == [
        "pi (2 seeds)", "a3c (2 seeds)", "demo-only (2 seeds)"]  # the plan's order
    assert "moving average of 10" in training.get_title()
    # Training: seed 1 always wins, seed 2 never: mean 0.5, band 0..1, over the time both
    # cover (the first to the last episode, 1 s to 60 s).
    line = training.get_lines()[0]
    assert np.allclose(line.get_ydata(), 0.5)
    assert line.get_xdata()[0] == pytest.approx(1.0) and line.get_xdata()[-1] == pytest.approx(
        60.0)
    band = training.collections[0].get_paths()[0].vertices
    assert band[:, 1].min() == pytest.approx(0.0) and band[:, 1].max() == pytest.approx(1.0)
    # Evaluation: at the points themselves, the mean and std of the two seeds.
    g = greedy.get_lines()[0]
    x, y = np.asarray(g.get_xdata()), np.asarray(g.get_ydata())
    for t, w1, w2 in zip(EVAL_TIMES, EVAL_WINS[1], EVAL_WINS[2]):
        assert np.interp(t, x, y) == pytest.approx((w1 + w2) / 2)
    assert greedy.get_xlabel() == "training time (seconds)"
    # Frames on the x axis, and another metric.
    fig = experiment_figure(tmp_path / "hand", "suicide", "learner-frames", window=5)
    assert "A3C workers" in fig.axes[1].get_xlabel()
    assert np.allclose(fig.axes[0].get_lines()[0].get_ydata(), 0.5)
    # Ties: no training episode of the hand-made runs is one; the evaluations' tie rate.
    fig = experiment_figure(tmp_path / "hand", "tie", "time", window=5)
    assert np.allclose(fig.axes[0].get_lines()[0].get_ydata(), 0.0)
    assert fig.axes[0].get_ylabel().startswith("tie rate")


def test_a_rate_band_is_cut_to_0_and_1(tmp_path):
    pytest.importorskip("matplotlib")
    import shutil

    from experiments.plots import experiment_figure
    exp = _hand_made(tmp_path)
    # A third seed of "pi" that wins every training episode, as seed 1 does: mean 2/3,
    # std 0.47, so mean + std would be 1.14 without the cut.
    shutil.copytree(exp / "pi" / "seed-1", exp / "pi" / "seed-3")
    training = experiment_figure(exp, "win", "time", window=10).axes[0]
    assert np.allclose(training.get_lines()[0].get_ydata(), 2 / 3)
    band = training.collections[0].get_paths()[0].vertices
    assert band[:, 1].max() == pytest.approx(1.0)
    assert band[:, 1].min() == pytest.approx(2 / 3 - np.sqrt(2) / 3)
    # Rewards are not shares: their band is drawn as it is (2 * win - 1 here, so 1.28 at
    # the top).
    training = experiment_figure(exp, "reward", "time", window=10).axes[0]
    band = training.collections[0].get_paths()[0].vertices
    assert band[:, 1].max() == pytest.approx(1 / 3 + 2 * np.sqrt(2) / 3)


def test_a_run_still_going_that_is_shorter_than_the_finished_ones_is_left_out(tmp_path):
    # A live experiment: seed 2 of "pi" has only begun (its evaluation reached 20 s, its
    # episodes 10 s) while seed 1 finished at 60 s. Its band is seed 1's alone, over seed
    # 1's whole run, and the legend says one run is left out; the other variants, whose
    # unfinished seed 2 reaches as far as seed 1, keep both seeds.
    pytest.importorskip("matplotlib")
    from experiments.plots import experiment_figure

    exp = _hand_made(tmp_path)
    young = exp / "pi" / "seed-2"
    rows = _csv(young / "eval.csv")
    _write_csv(young / "eval.csv", [r for r in rows if float(r["time_s"]) <= 20.0])
    episodes = _csv(young / "episodes.csv")
    _write_csv(young / "episodes.csv", [e for e in episodes if float(e["time"]) <= T0 + 10])
    fig = experiment_figure(exp, "win", "time", window=10)
    training, greedy, _ = fig.axes
    assert [ln.get_label() for ln in greedy.get_lines()] == [
        "pi (1 seed, 1 still running not shown)", "a3c (2 seeds)", "demo-only (2 seeds)"]
    g = greedy.get_lines()[0]
    assert g.get_xdata()[-1] == pytest.approx(60.0)
    assert np.interp(60.0, g.get_xdata(), g.get_ydata()) == pytest.approx(EVAL_WINS[1][-1])
    t = training.get_lines()[0]
    assert t.get_label() == "pi (1 seed, 1 still running not shown)"
    assert t.get_xdata()[-1] == pytest.approx(60.0) and np.allclose(t.get_ydata(), 1.0)


def test_the_summary_of_known_curves(tmp_path):
    s = summarize(_hand_made(tmp_path))
    assert list(s["variants"]) == ["pi", "a3c", "demo-only"]
    pi = s["variants"]["pi"]
    assert pi["seeds"] == [1, 2] and pi["finished"] == 1
    assert pi["frames"]["mean"] == 6000 and pi["frames"]["std"] == 0
    assert pi["demonstrator_updates"]["mean"] == 240
    assert pi["training_suicide_rate"]["mean"] == 0.5 and pi["training_suicide_rate"]["std"] == 0.5
    assert s["variants"]["demo-only"]["training_suicide_rate"]["n"] == 0
    # By quarter of training time: seed 1 wins every episode, seed 2 suicides in every one.
    quarters = pi["training_quarters"]
    assert len(quarters) == 4
    for q in quarters:
        assert q["win"]["values"] == [1.0, 0.0] and q["suicide"]["values"] == [0.0, 1.0]
        assert q["tie"]["mean"] == 0 and q["length"]["mean"] == 30
    assert all(q["win"]["n"] == 0 for q in s["variants"]["demo-only"]["training_quarters"])
    text = format_summary(s)
    assert "by quarter of each run's training time" in text
    assert "50% / 0% / 50%, 30" in text
    g = pi["eval"]["greedy"]
    assert (g["final_win_rate"]["mean"], g["final_win_rate"]["std"]) == (0.75, 0.25)
    assert g["best_win_rate"]["values"] == [1.0, 0.5]
    assert g["final_suicide_rate"]["values"] == [0.0, 0.5]
    assert g["reach"]["20%"]["time_s"]["values"] == [20.0, 40.0]
    assert g["reach"]["20%"]["frames"]["mean"] == 30_000
    assert (g["reach"]["50%"]["time_s"]["mean"], g["reach"]["50%"]["time_s"]["std"]) == (50.0,
                                                                                       10.0)
    assert g["reach"]["80%"]["reached"] == 1 and g["reach"]["80%"]["of"] == 2
    text = CliRunner().invoke(main, ["summarize", str(tmp_path / "hand")]).output
    assert "not reached" not in text.split("evaluation, greedy")[1].split("\n")[3]
    assert "(1/2)" in text


def test_action_filter_modes_get_their_own_panels_and_tables(tmp_path):
    exp = _hand_made(tmp_path, filtered=("greedy+filter", "sampled+filter"))
    s = summarize(exp)
    assert s["modes"] == ["greedy", "sampled", "greedy+filter", "sampled+filter"]
    a3c, pi = s["variants"]["a3c"], s["variants"]["pi"]
    final = 1 - int(4 * EVAL_WINS[1][-1]) / 4, 1 - int(4 * EVAL_WINS[2][-1]) / 4
    assert a3c["eval"]["sampled+filter"]["final_win_rate"]["mean"] == pytest.approx(
        sum(final) / 2)
    assert pi["eval"]["sampled+filter"]["final_win_rate"]["mean"] is None  # no such rows
    text = format_summary(s)
    assert "evaluation, greedy+filter policy" in text
    (tmp_path / "b").mkdir()
    plain = format_summary(summarize(_hand_made(tmp_path / "b")))
    assert "evaluation, greedy policy" in plain and "+filter" not in plain
    # A variant name longer than the column is printed whole in every table.
    long_name = "pi-a3c-32-safe-progress-imitation-3"
    s["variants"] = {long_name if k == "pi" else k: v for k, v in s["variants"].items()}
    named = [ln for ln in format_summary(s).splitlines() if ln.startswith("pi-a3c-32")]
    assert named and all(ln.startswith(long_name + " ") for ln in named)
    pytest.importorskip("matplotlib")
    from experiments.plots import experiment_figure
    fig = experiment_figure(exp, "win", "time", window=10)
    assert len(fig.axes) == 5
    assert [len(ax.get_lines()) for ax in fig.axes[3:]] == [1, 1]  # the a3c variant only


def test_the_commit_is_read_once_when_the_runner_starts(monkeypatch):
    # The runs fork from processes that loaded the code when the runner started, so the
    # commit recorded for every run is the one read then, not the checkout's later HEAD.
    import subprocess as sp

    from experiments import runner as ex

    calls = []
    real_run = sp.run

    def counting(args, *a, **k):
        calls.append(args)
        return real_run(args, *a, **k)

    ex.code_version.cache_clear()
    monkeypatch.setattr(ex.subprocess, "run", counting)
    first = ex.code_version()
    assert ex.code_version() is first and len(calls) == 2  # rev-parse and status, once
    ex.code_version.cache_clear()
