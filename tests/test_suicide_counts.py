"""Both suicide counts (issue 8 item 3) through the stats, the CSVs and evaluation: the
paper's ("suicide": own blast or own flames later) is the default everywhere, the narrower
blast-only count travels as "suicide_blast", and files or checkpoints written before it
existed still load and grow."""
from __future__ import annotations

import csv

from parameter_server.metrics import MetricsWriter
from parameter_server.stats import Tally
from workers.launch.eval_loop import EVAL_COLUMNS, append_rows, read_rows
from workers.evaluate import EvalResult

WALKED_IN = {"reward": -1.0, "length": 9, "result": "loss", "suicide": True, "frames": 9,
             "suicide_blast": False}
BLASTED = dict(WALKED_IN, suicide_blast=True)
OLD_WORKER = {"reward": 1.0, "length": 30, "result": "win", "suicide": False, "frames": 30}


def test_the_stats_count_both_and_rate_the_papers_by_default():
    tally = Tally()
    for ep in (WALKED_IN, BLASTED, OLD_WORKER, OLD_WORKER):
        tally.add_episode(ep)
    s = tally.summary()
    assert (s["suicides"], s["suicide_rate"]) == (2, 0.5)
    assert (s["suicides_blast"], s["suicide_blast_rate"]) == (1, 0.25)
    assert s["recent"]["suicide_rate"] == 0.5 and s["recent"]["suicide_blast_rate"] == 0.25


def test_a_checkpointed_tally_from_before_the_blast_count_loads():
    old = Tally()
    old.add_episode(BLASTED)
    state = old.to_state()
    del state["suicides_blast"]
    state["recent"] = [e[:4] for e in state["recent"]]  # the old 4-field entries
    back = Tally.from_state(state)
    assert back.suicides == 1 and back.suicides_blast == 0
    assert back.summary()["recent"]["suicide_blast_rate"] == 0.0


def test_episodes_csv_gains_the_column_and_an_old_file_keeps_its_header(tmp_path):
    new_dir, old_dir = tmp_path / "new", tmp_path / "old"
    writer = MetricsWriter(new_dir, tensorboard=False)
    writer.write_episodes([(1.0, 3, "a3c", "a3c-0", WALKED_IN)])
    [row] = list(csv.DictReader((new_dir / "episodes.csv").open()))
    assert (row["suicide"], row["suicide_blast"]) == ("1", "0")
    old_dir.mkdir()
    header = "time,version,role,worker_id,reward,length,result,suicide,frames\n"
    (old_dir / "episodes.csv").write_text(header)
    MetricsWriter(old_dir, tensorboard=False).write_episodes([(1.0, 3, "a3c", "w", BLASTED)])
    lines = (old_dir / "episodes.csv").read_text().splitlines()
    assert lines[0] + "\n" == header and lines[1].count(",") == header.count(",")


def test_episodes_csv_says_how_much_the_opponent_lapsed(tmp_path):
    writer = MetricsWriter(tmp_path, tensorboard=False)
    writer.write_episodes([(1.0, 3, "a3c", "a3c-0", dict(WALKED_IN, lapse=0.625)),
                           (2.0, 4, "a3c", "a3c-0", OLD_WORKER)])
    rows = list(csv.DictReader((tmp_path / "episodes.csv").open()))
    assert [r["lapse"] for r in rows] == ["0.625", "0"]


def test_eval_rows_carry_both_counts_and_an_old_eval_csv_keeps_its_columns(tmp_path):
    result = EvalResult("greedy", 4, 0, 0, 4, 4, 12.0, -1.0, suicides_blast=3)
    d = result.to_dict()
    assert (d["suicide_rate"], d["suicide_blast_rate"]) == (1.0, 0.75)
    row = {"version": 1, "mode": "greedy", "suicides": 4, "suicides_blast": 3}
    path = tmp_path / "eval.csv"
    append_rows(path, [row])
    assert read_rows(path)[0]["suicides_blast"] == "3"
    old = tmp_path / "old.csv"
    old_columns = [c for c in EVAL_COLUMNS if "blast" not in c]
    old.write_text(",".join(old_columns) + "\n")
    append_rows(old, [row])
    [back] = read_rows(old)
    assert list(back) == old_columns and back["suicides"] == "4"
