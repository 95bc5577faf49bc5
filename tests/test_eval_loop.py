"""Evaluation during training (workers/launch/eval_loop.py) and the frame budget: the evaluator
against a real server that a real worker updates writes eval.csv rows whose versions
increase; a real training run with an evaluator process stops at its frame budget and
evaluates its final checkpoint; the CSV helpers keep rows whole and in order."""
from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import torch

from parameter_server.client import ServerClient
from parameter_server.server import ParameterServer
from workers.config import TrainConfig, build_config, parse_interval
from workers.launch.eval_loop import (EVAL_COLUMNS, EvalLoop, append_rows, counters_of,
                               drop_rows_after, eval_rows, eval_seed, read_rows)
from workers.evaluate import EvalResult
from workers.model import initial_weights
from workers.launch.supervisor import train


def test_the_evaluator_pulls_new_versions_from_a_real_server(tmp_path):
    """EvalLoop against a real server (a thread of this process) that a real worker keeps
    updating: every round evaluates a newer version, with the server's counters."""
    server = ParameterServer(initial_weights(8, seed=0), "tcp://127.0.0.1:*",
                             "tcp://127.0.0.1:*", tmp_path / "server", checkpoint_every_s=0,
                             tensorboard=False)
    stop = threading.Event()
    threads = [threading.Thread(target=server.run, kwargs={"stop_event": stop}, daemon=True)]
    cfg = TrainConfig(t_max=8, timeout_s=5.0, eval_every_s=0.2, eval_games=1)

    def push_now_and_then() -> None:
        # A stand-in for a worker, through the real protocol: zero gradients bump the
        # version, and each push reports 10 frames of play.
        with ServerClient(server.endpoint, "a3c", "a3c-t", timeout_s=5.0) as client:
            welcome = client.register()
            grads = {k: np.zeros_like(v) for k, v in welcome.weights.items()}
            version = welcome.version
            while not stop.is_set():
                version = client.push(version, grads, 10, want_weights=False).version
                time.sleep(0.05)

    threads.append(threading.Thread(target=push_now_and_then, daemon=True))
    for t in threads:
        t.start()
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    # A row from weights a resumed server no longer has: dropped when the loop connects.
    append_rows(run_dir / "eval.csv", eval_rows(10**9, counters_of(None),
                                                [_result("greedy", 1)], 0, 0.1))
    try:
        lines: list[str] = []
        loop = EvalLoop(cfg, server.endpoint, server.stats_endpoint, run_dir, lines.append)
        assert loop.run(max_rounds=3) == 3
        assert server.snapshot()["workers"]["evaluator"]["role"] == "evaluator"
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=20)
    rows = read_rows(run_dir / "eval.csv")
    assert any("dropped them" in line for line in lines)
    assert [r["mode"] for r in rows] == ["greedy", "sampled"] * 3
    for mode in ("greedy", "sampled"):
        mine = [r for r in rows if r["mode"] == mode]
        versions = [int(r["version"]) for r in mine]
        assert versions == sorted(set(versions)) and versions[-1] > 0  # strictly increasing
        frames = [int(r["frames"]) for r in mine]
        assert frames == sorted(frames) and frames[-1] > 0
        assert [r["seed"] for r in mine] == [str(eval_seed(0, i)) for i in range(3)]
        for r in mine:
            assert int(r["wins"]) + int(r["ties"]) + int(r["losses"]) == int(r["games"]) == 1
            assert int(r["a3c_frames"]) == int(r["frames"])  # only the A3C worker plays
            assert float(r["time_s"]) > 0


def test_training_with_evaluation_and_a_frame_budget(tmp_path):
    run_dir = tmp_path / "run"
    lines: list[str] = []
    cfg = TrainConfig(workers=1, demonstrators=0, envs_per_worker=1, t_max=10, duration_s=90.0,
                      max_frames=2000, eval_every_s=1.0, eval_games=2, eval_nice=0,
                      run_dir=str(run_dir),
                      progress_every_s=2.0, checkpoint_every_s=600.0)
    summary = train(cfg, echo=lines.append)
    # The frame budget ended the run, long before its duration.
    assert summary.stop_reason == "max_frames", lines
    assert summary.elapsed_s < 85
    stopped = json.loads((run_dir / "stopped.json").read_text())
    assert stopped["reason"] == "max_frames" and stopped["frames"] >= 2000

    rows = read_rows(run_dir / "eval.csv")
    assert rows and list(rows[0]) == list(EVAL_COLUMNS)
    for mode in ("greedy", "sampled"):
        mine = [r for r in rows if r["mode"] == mode]
        # How many rounds fit in the run depends on the machine's load; at least the final
        # checkpoint's is there.
        versions = [int(r["version"]) for r in mine]
        assert versions and versions == sorted(set(versions)), versions
        for r in mine:
            assert int(r["wins"]) + int(r["ties"]) + int(r["losses"]) == int(r["games"]) == 2
            assert float(r["win_rate"]) == int(r["wins"]) / 2
            assert int(r["a3c_frames"]) + int(r["demonstrator_frames"]) == int(r["frames"])
    # Greedy and sampled play the same round: same version, counters and seed.
    by_version = {}
    for r in rows:
        by_version.setdefault(r["version"], []).append(r)
    assert all(len(pair) == 2 and pair[0]["seed"] == pair[1]["seed"]
               and pair[0]["frames"] == pair[1]["frames"] for pair in by_version.values())
    # The last round is the final checkpoint's, at or past the budget.
    assert [r["final"] for r in rows[-2:]] == ["1", "1"]
    assert int(rows[-1]["frames"]) >= 2000
    assert "evaluator" in (run_dir / "logs" / "evaluator.log").read_text()


def _result(mode: str, wins: int) -> EvalResult:
    return EvalResult(mode, 4, wins, 4 - wins, 0, 1, 100.0, -0.5)


def test_rows_append_whole_and_a_resume_drops_rows_of_lost_versions(tmp_path):
    path = tmp_path / "eval.csv"
    counters = counters_of({"total_uptime_s": 12.5, "frames": 900, "updates": 80,
                            "roles": {"a3c": {"frames": 600, "accepted": 50},
                                      "demonstrator": {"frames": 300, "accepted": 30}}})
    for version in (0, 10, 20):
        append_rows(path, eval_rows(version, counters, [_result("greedy", 1),
                                                        _result("sampled", 3)], 7, 0.5))
    rows = read_rows(path)
    assert [r["version"] for r in rows] == ["0", "0", "10", "10", "20", "20"]
    assert rows[1]["win_rate"] == "0.75" and rows[0]["demonstrator_updates"] == "30"
    assert rows[0]["time_s"] == "12.5" and rows[0]["mean_reward"] == "-0.5"
    assert path.read_text().count("version,") == 1  # one header
    assert drop_rows_after(path, 10) == 2
    assert [r["version"] for r in read_rows(path)] == ["0", "0", "10", "10"]
    assert drop_rows_after(path, 10) == 0


def test_counters_without_a_snapshot_are_blank(tmp_path):
    path = tmp_path / "eval.csv"
    append_rows(path, eval_rows(3, counters_of(None), [_result("greedy", 0)], 1, 0.1))
    row = read_rows(path)[0]
    assert row["frames"] == "" and row["time_s"] == "" and row["version"] == "3"


def test_eval_seeds_are_fresh_per_round_and_shared_by_variants():
    assert eval_seed(1, 0) != eval_seed(1, 1) != eval_seed(2, 1)
    assert eval_seed(1, 5) == eval_seed(1, 5)


@pytest.mark.parametrize("text, seconds", [(None, 0.0), ("off", 0.0), (0, 0.0), ("0s", 0.0),
                                           ("90s", 90.0), ("2m", 120.0), (1.5, 1.5)])
def test_eval_every_may_be_off(text, seconds):
    assert parse_interval(text) == seconds
    assert build_config({"eval_every": text}).eval_every_s == seconds


@pytest.mark.parametrize("bad, match", [({"eval_every_s": -1.0}, "eval_every_s"),
                                        ({"eval_games": 0}, "eval_games"),
                                        ({"max_frames": 0}, "max_frames"),
                                        ({"eval_nice": 25}, "eval_nice")])
def test_new_fields_refuse_bad_values(bad, match):
    with pytest.raises(ValueError, match=match):
        build_config(bad)


@pytest.mark.parametrize("mode", ["greedy", "greedy+filter"])
def test_batched_evaluation_is_each_game_played_alone(mode):
    # The evaluator plays its games in lockstep, one batched forward per step; each game
    # is exactly the game its own match plays alone, one forward at a time, with the same
    # network (the kernel-stepped match is held to the reference engine elsewhere).
    from workers.evaluate import evaluate_model
    from workers.model import build_model
    from benchmarks.single_game import collect, network_chooser
    from workers.rollout import KernelMatch
    from workers.seeding import GAMES, as_sequence, child

    torch.set_num_threads(1)  # as the evaluator runs (two threads crawl on a busy machine)
    model = build_model(8, seed=3)
    result = evaluate_model(model, "mini", "static", 4, mode, seed=9)
    reports = []
    for g in range(4):
        match = KernelMatch("mini", "static", child(as_sequence(9), GAMES, g))
        choose = network_chooser(model, np.random.default_rng(0), greedy=True,
                                 action_filter=mode.endswith("+filter"))
        while not (episodes := collect(match, choose, t_max=800).episodes):
            pass
        reports.append(episodes[0])
    assert result.games == 4
    assert result.wins == sum(r["result"] == "win" for r in reports)
    assert result.ties == sum(r["result"] == "tie" for r in reports)
    assert result.suicides == sum(bool(r["suicide"]) for r in reports)
    assert result.mean_length == pytest.approx(np.mean([r["length"] for r in reports]))


def test_an_evaluator_refused_by_the_server_waits_and_tries_again(tmp_path):
    # A server at its worker cap answers the evaluator's hello with ERROR; the evaluator
    # backs off and registers once the silent worker holding the only place counts as gone.
    server = ParameterServer(initial_weights(8, seed=0), "tcp://127.0.0.1:*",
                             "tcp://127.0.0.1:*", tmp_path / "server", checkpoint_every_s=0,
                             tensorboard=False, max_workers=1, alive_after_s=1.0)
    stop = threading.Event()
    thread = threading.Thread(target=server.run, kwargs={"stop_event": stop}, daemon=True)
    thread.start()
    try:
        with ServerClient(server.endpoint, "a3c", "a3c-silent", timeout_s=5.0) as client:
            client.register()  # takes the only place, then says nothing more
        run_dir = tmp_path / "run"
        run_dir.mkdir()
        lines: list[str] = []
        cfg = TrainConfig(timeout_s=2.0, eval_every_s=0.2, eval_games=1)
        loop = EvalLoop(cfg, server.endpoint, server.stats_endpoint, run_dir, lines.append)
        deadline = time.monotonic() + 60
        assert loop.run(should_stop=lambda: time.monotonic() > deadline, max_rounds=1) == 1
    finally:
        stop.set()
        thread.join(timeout=20)
    assert any("at most 1 workers" in line and "trying again" in line for line in lines)
    assert server.snapshot()["workers"]["evaluator"]["role"] == "evaluator"
